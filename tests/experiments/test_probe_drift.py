"""A probe drifting 1 mm/s relative to the robot (issue 6): the registration follows it within 1 mm."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide import geometry
from echoguide.experiments.servo import TIP_OFFSET_US_MM, make_registration
from echoguide.pipeline import servo_metrics, servo_tank_rig, simulate_servo
from echoguide.robot.servo import UltrasoundServo
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

DURATION_S = 8.0
CONVERGED_S = 3.0  # the settling time the experiment's figures exclude: registration, then the robot's approach


def _drift_run(registration: str):
    """60 bpm, seed 0, no predictor, 8 s: shorter than the README's figures (``echoguide experiment servo
    --probe-drift 1 --predictor ekg-fourier --bpm 60 [--registration thesis]``, 13 s), so its own figures
    (quoted below, measured 2026-12-18; simulated time, so deterministic) differ from the README's."""
    rig = servo_tank_rig(bpm=60.0, seed=0, cam_stroke_mm=5.0, tip_offset_us_mm=TIP_OFFSET_US_MM,
                         probe_drift_mm_s=1.0)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm,
                            registration=make_registration(registration, drifting=True))
    run = simulate_servo(rig, DURATION_S, servo=servo,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker())
    return rig, run, servo


@pytest.mark.slow
def test_registration_follows_a_probe_drifting_1_mm_per_s():
    rig, run, _ = _drift_run("trajectory")
    # the drift is real: the true robot_from_us moved the field centre by 8 mm, so a frozen
    # registration would be 8 mm off by the end
    centre = np.array([0.0, 0.0, 48.0])
    moved = np.linalg.norm(geometry.apply_transform(rig.robot_from_us_at(DURATION_S), centre)
                           - geometry.apply_transform(rig.robot_from_us_at(0.0), centre))
    assert moved > 7.0
    late = run.volume_t_s >= CONVERGED_S
    err = run.registration_workspace_error_mm[late]  # per volume, against the truth at its acquisition
    assert np.isfinite(err).mean() > 0.9, "registration not updated on most volumes"
    # within 1 mm over the whole workspace (20 mm around the target), so in rotation too (the bounds are
    # issue 6's): measured 0.45 mm max, 1.0 degree max from 3 s; 4.0 mm / 10.9 degrees in the first second,
    # while the window holds too little motion and the rotation is still the markers'
    assert np.nanmax(err) <= 1.0, float(np.nanmax(err))
    assert np.nanmax(run.registration_error_deg[late]) <= 3.0
    m = servo_metrics(run, start_s=CONVERGED_S)  # the servo keeps working on top of it (no predictor: lag 112 ms)
    assert m.tracking_fraction > 0.95 and m.rms_mm < 2.5


@pytest.mark.slow
def test_thesis_registration_is_off_by_the_marker_roll_bias():
    """The comparison the trajectory filter exists for: Eq. 4.2's rotation inherits the markers' roll error."""
    rig, run, servo = _drift_run("thesis")
    late = run.volume_t_s >= CONVERGED_S
    # measured from 3 s: 11.6 degrees median (11.1-11.9), 4.56 mm max over the workspace. Asserted with a
    # margin of 1 degree / 1 mm around those for floating-point differences of the trackers between platforms
    # (README: 12 degrees, 12.0 and 4.6 mm max in its 13 s run with prediction)
    assert 10.6 <= np.nanmedian(run.registration_error_deg[late]) <= 12.6
    assert 3.5 <= np.nanmax(run.registration_workspace_error_mm[late]) <= 5.6
    # README: "about the shaft": the estimate's rotation error (us frame) turns about the shaft's axis
    # (measured |cos| 0.9996 between the two axes at the end of the run; > 0.98: within 11.5 degrees)
    T_est, T_true = servo.registration_estimate.robot_from_us, rig.robot_from_us_at(DURATION_S)
    q = geometry.rotation_to_quaternion(T_true[:3, :3].T @ T_est[:3, :3])
    assert np.degrees(2 * np.arccos(min(1.0, abs(q[0])))) > 10.0
    assert abs(q[1:] / np.linalg.norm(q[1:]) @ rig.instrument_placement(DURATION_S).direction) > 0.98


def test_workspace_error_is_the_largest_error_20_mm_around_the_target():
    """README: "its largest error over the workspace (20 mm around the target)": the true target and the
    six points 20 mm from it along the us axes, through the estimate against through the truth."""
    from types import SimpleNamespace

    from echoguide.pipeline import WORKSPACE_RADIUS_MM, _registration_error

    assert WORKSPACE_RADIUS_MM == 20.0
    T_true = geometry.make_transform(geometry.axis_angle_to_rotation(np.array([0.2, -1.0, 0.4]), 0.7),
                                     np.array([150.0, -30.0, 60.0]))
    target = np.array([3.0, -2.0, 45.0])
    # 1 degree about the us z axis through the target: the +-x and +-y points move 2 * 20 * sin(0.5 deg)
    about_target = geometry.compose(geometry.make_transform(None, target),
                                    geometry.make_transform(geometry.axis_angle_to_rotation(np.array([0, 0, 1.0]),
                                                                                            np.radians(1.0))),
                                    geometry.make_transform(None, -target))
    _, deg, ws = _registration_error(SimpleNamespace(robot_from_us=T_true @ about_target), T_true, target)
    assert deg == pytest.approx(1.0, abs=1e-9)
    assert ws == pytest.approx(2 * 20.0 * np.sin(np.radians(0.5)), abs=1e-9)  # 0.349 mm
    # a pure 0.5 mm shift is 0.5 mm everywhere; no estimate yet: NaN
    shift = geometry.make_transform(None, np.array([0.3, 0.0, -0.4]))
    centre_mm, deg, ws = _registration_error(SimpleNamespace(robot_from_us=T_true @ shift), T_true, target)
    assert centre_mm == pytest.approx(0.5, abs=1e-9) and ws == pytest.approx(0.5, abs=1e-9)
    assert deg == pytest.approx(0.0, abs=1e-6)
    assert all(np.isnan(_registration_error(None, T_true, target)))
