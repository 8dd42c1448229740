"""The servo pipeline in simulated time: determinism, thesis latencies, closed-loop following; the rigs; helpers.

The real-time loops are tested in tests/runtime/."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.pipeline import PipelineTiming, lag_by_xcorr_s, servo_metrics, simulate_servo
from echoguide.robot.servo import UltrasoundServo
from echoguide.sim.rigs import servo_tank_rig
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

OFFSET = (-4.0, 0.0, -5.0)


def _run(duration_s=3.0, bpm=60.0, seed=1, timing=PipelineTiming()):
    rig = servo_tank_rig(bpm=bpm, seed=seed, cam_stroke_mm=5.0, tip_offset_us_mm=OFFSET)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm)
    run = simulate_servo(rig, duration_s, servo=servo,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker(), timing=timing)
    return rig, servo, run


@pytest.fixture(scope="module")
def run60():
    return _run()


@pytest.mark.slow
def test_simulated_time_is_deterministic(run60):
    _, _, a = run60
    _, _, b = _run()
    for name in ("tip_mm", "force_N", "target_us_mm", "registration_error_mm"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # the README's rates: the loop steps at 1 kHz, volumes come at 25 per second (exact in simulated time)
    np.testing.assert_allclose(np.diff(a.t_s), 1e-3, atol=1e-9)
    np.testing.assert_allclose(np.diff(a.volume_t_s), 0.04, atol=1e-9)


def test_heart_rig_holds_the_tip_5_mm_from_the_target():
    """The demo's rig (README: "keeps its tip 5 mm from the X fiducial"): exact geometry."""
    from echoguide import geometry
    from echoguide.sim.rigs import servo_heart_rig

    rig = servo_heart_rig(bpm=60.0, seed=0, duration_s=5.0)
    for t in (0.0, 0.37, 1.1):
        target_robot = geometry.apply_transform(rig.robot_from_us_at(t), rig.target_center_us(t))
        assert np.linalg.norm(rig.desired_tip_robot(t) - target_robot) == pytest.approx(5.0, abs=1e-9)


def test_thesis_latencies_and_following(run60):
    rig, servo, run = run60
    m = servo_metrics(run, start_s=1.5)
    # 30 ms imaging + 30 ms tracking: every target result is 60 ms old when the loop first uses it
    assert m.latency_ms_median == pytest.approx(60.0, abs=1.0)
    assert m.latency_ms_p99 <= 61.0
    assert servo.registered and m.registration_error_mm < 1.0
    assert m.target_tracked_fraction > 0.9 and m.target_rms_mm < 0.5
    # the robot follows a 5 mm cam stroke with a lag above the 60 ms of imaging and tracking
    assert m.tracking_fraction > 0.95
    assert 60.0 < m.lag_ms < 200.0
    assert m.rms_mm < 2.5
    # the volumes show the instrument where the robot held it at acquisition
    err = np.linalg.norm(run.instrument_tip_us_mm - run.instrument_tip_true_us_mm, axis=1)
    assert np.nanmedian(err[25:]) < 0.6


def test_volumes_render_the_robot_pose():
    rig = servo_tank_rig(bpm=60.0, seed=2, tip_offset_us_mm=OFFSET)
    w = rig.wrist0_mm + np.array([3.0, -2.0, 1.0])
    pl = rig.placement_for_wrist(w, 0.0)
    rig.hold(pl)
    sim = rig.scene.simulate(0.0, 0)
    np.testing.assert_allclose(sim.truth.instrument_tip_mm, pl.tip_mm)
    # and that placement is the robot's tip through the true registration
    from echoguide import geometry
    np.testing.assert_allclose(geometry.apply_transform(rig.robot_from_us_at(0.0), pl.tip_mm),
                               rig.kinematics.tip_for_wrist(w), atol=1e-9)


def test_lag_by_cross_correlation_recovers_a_known_delay():
    dt = 1e-3
    t = np.arange(0, 6, dt)
    x = np.sin(2 * np.pi * t) + 0.3 * np.sin(2 * np.pi * 3 * t + 0.4)
    delayed = np.sin(2 * np.pi * (t - 0.0874)) + 0.3 * np.sin(2 * np.pi * 3 * (t - 0.0874) + 0.4)
    assert lag_by_xcorr_s(x, delayed, dt) == pytest.approx(0.0874, abs=5e-4)
    assert lag_by_xcorr_s(delayed, x, dt) == pytest.approx(-0.0874, abs=5e-4)


def test_timing_validation():
    with pytest.raises(ValueError, match="multiple"):
        PipelineTiming(rate_hz=30.0, control_hz=1000.0)
    with pytest.raises(ValueError, match="imaging_delay_s"):
        PipelineTiming(imaging_delay_s=-0.01)
    rig = servo_tank_rig(bpm=60.0, seed=1)
    with pytest.raises(ValueError, match="duration_s"):
        simulate_servo(rig, 0.0, servo=UltrasoundServo(rig.kinematics), instrument_tracker=None, target_tracker=None)
