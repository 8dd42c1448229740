"""A probe drifting 1 mm/s relative to the robot (issue 6): the registration follows it within 1 mm."""

from __future__ import annotations

import numpy as np

from echoguide import geometry
from echoguide.experiments.servo import TIP_OFFSET_US_MM, make_registration
from echoguide.pipeline import servo_metrics, servo_tank_rig, simulate_servo
from echoguide.robot.servo import UltrasoundServo
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

DURATION_S = 8.0
CONVERGED_S = 3.0  # the settling time the experiment's figures exclude: registration, then the robot's approach


def _drift_run(registration: str):
    rig = servo_tank_rig(bpm=60.0, seed=0, cam_stroke_mm=5.0, tip_offset_us_mm=TIP_OFFSET_US_MM,
                         probe_drift_mm_s=1.0)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm,
                            registration=make_registration(registration, drifting=True))
    run = simulate_servo(rig, DURATION_S, servo=servo,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker())
    return rig, run


def test_registration_follows_a_probe_drifting_1_mm_per_s():
    rig, run = _drift_run("trajectory")
    # the drift is real: the true robot_from_us moved the field centre by 8 mm, so a frozen
    # registration would be 8 mm off by the end
    centre = np.array([0.0, 0.0, 48.0])
    moved = np.linalg.norm(geometry.apply_transform(rig.robot_from_us_at(DURATION_S), centre)
                           - geometry.apply_transform(rig.robot_from_us_at(0.0), centre))
    assert moved > 7.0
    late = run.volume_t_s >= CONVERGED_S
    err = run.registration_workspace_error_mm[late]  # per volume, against the truth at its acquisition
    assert np.isfinite(err).mean() > 0.9, "registration not updated on most volumes"
    # within 1 mm over the whole workspace (20 mm around the target), so in rotation too:
    # measured 0.74 mm max, 1.7 degrees max from 3 s (seed 0); 1.55 mm / 3.9 degrees in the first second
    assert np.nanmax(err) <= 1.0, float(np.nanmax(err))
    assert np.nanmax(run.registration_error_deg[late]) <= 3.0
    m = servo_metrics(run, start_s=CONVERGED_S)  # the servo keeps working on top of it (no predictor: lag ~110 ms)
    assert m.tracking_fraction > 0.95 and m.rms_mm < 2.5


def test_thesis_registration_is_off_by_the_marker_roll_bias():
    """The comparison the trajectory filter exists for: Eq. 4.2's rotation inherits the markers' roll error."""
    _, run = _drift_run("thesis")
    late = run.volume_t_s >= CONVERGED_S
    # measured 10-12 degrees (the helix read ~0.1 mm off), 3-4 mm over the workspace
    assert np.nanmedian(run.registration_error_deg[late]) > 5.0
    assert np.nanmax(run.registration_workspace_error_mm[late]) > 1.5
