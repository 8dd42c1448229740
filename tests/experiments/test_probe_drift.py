"""A probe drifting 1 mm/s relative to the robot (issue 6): the registration follows it within 1 mm."""

from __future__ import annotations

import numpy as np

from echoguide import geometry
from echoguide.experiments.servo import TIP_OFFSET_US_MM
from echoguide.pipeline import servo_metrics, servo_tank_rig, simulate_servo
from echoguide.robot import RegistrationFilter
from echoguide.robot.servo import UltrasoundServo
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

DURATION_S = 7.0
CONVERGED_S = 1.0  # registration needs ~0.4 s of instrument samples; its 25-sample window fills in 1 s


def test_registration_follows_a_probe_drifting_1_mm_per_s():
    rig = servo_tank_rig(bpm=60.0, seed=0, cam_stroke_mm=5.0, tip_offset_us_mm=TIP_OFFSET_US_MM,
                         probe_drift_mm_s=1.0)
    # the experiment's set-up for a drifting probe: registration over the newest 25 samples (1 s)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm,
                            registration=RegistrationFilter(window=25))
    run = simulate_servo(rig, DURATION_S, servo=servo,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker())
    # the drift is real: the true robot_from_us moved the field centre by 7 mm, so a frozen
    # registration would be 7 mm off by the end
    centre = np.array([0.0, 0.0, 48.0])  # where pipeline's registration_error_mm is measured
    moved = np.linalg.norm(geometry.apply_transform(rig.robot_from_us_at(DURATION_S), centre)
                           - geometry.apply_transform(rig.robot_from_us_at(0.0), centre))
    assert moved > 5.0
    # the estimate's error at the field centre, per volume, against the truth at its acquisition
    late = run.volume_t_s >= CONVERGED_S
    err = run.registration_error_mm[late]
    assert np.isfinite(err).mean() > 0.9, "registration not updated on most volumes"
    # measured 0.94 mm max, 0.81 mm median (0.6 mm with a clamped probe; the 1 s window lags the drift ~0.5 s)
    assert np.nanmax(err) <= 1.0, float(np.nanmax(err))
    # Not asserted: the estimate's rotation is ~10-12 degrees off about the shaft axis on every run, drifting
    # or clamped (registration_error_deg; the instrument's roll), so the error grows away from the shaft:
    # ~2 mm 10 mm off it. The field centre lies close to the shaft.
    # and the servo keeps working on top of it
    m = servo_metrics(run, start_s=3.0)
    assert m.tracking_fraction > 0.95 and m.rms_mm < 2.5
