"""UltrasoundServo: Eq. 4.13 target mapping, registration gate, dropouts, and the watchdog on a real plant."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from echoguide import geometry
from echoguide.devices.port_kinematics import PortKinematics
from echoguide.sim.robot import SimulatedPhantom
from echoguide.robot.servo import UltrasoundServo

ROBOT_FROM_US = geometry.make_transform(geometry.axis_angle_to_rotation(np.array([0.0, 1.0, 1.0]), 0.5),
                                        np.array([20.0, 10.0, -30.0]))
KIN = PortKinematics(np.array([0.0, 0.0, 60.0]), 150.0, 0.4)
WRIST0 = np.array([30.0, 10.0, 180.0])


def _instrument(w, found=True):
    us_from_instr = geometry.invert_transform(ROBOT_FROM_US) @ KIN.robot_from_instr(w)
    return SimpleNamespace(found=found, us_from_instr=us_from_instr if found else None)


def _target(p_us, t_s, found=True):
    return SimpleNamespace(found=found, position_mm=np.asarray(p_us, float) if found else None, timestamp_s=t_s)


def _registered_servo(**kw):
    s = UltrasoundServo(KIN, tip_offset_us_mm=(0.0, 0.0, -5.0), **kw)
    for _ in range(10):
        s.add_instrument(_instrument(WRIST0), WRIST0)
    assert s.registered
    return s


def test_target_maps_through_the_registration_with_the_offset():
    s = _registered_servo()
    p_us = np.array([1.0, 2.0, 40.0])
    tgt = s.add_target(_target(p_us, 1.0), received_s=1.03, tracked_s=1.06)
    np.testing.assert_allclose(tgt.tip_mm, geometry.apply_transform(ROBOT_FROM_US, p_us + [0, 0, -5.0]), atol=1e-9)
    assert (tgt.acquired_s, tgt.received_s, tgt.tracked_s) == (1.0, 1.03, 1.06)


def test_no_motion_before_registration():
    s = UltrasoundServo(KIN)
    s.add_instrument(_instrument(WRIST0), WRIST0)  # one sample: not enough
    s.add_target(_target([0, 0, 40.0], 0.0), received_s=0.03, tracked_s=0.06)
    out = s.command(0.07, SimulatedPhantom(wrist_mm=WRIST0).read())
    assert out.mode == "hold"


def test_watchdog_stops_the_robot_within_one_period_of_tracking_loss_and_nothing_moves_on_stale_data():
    """Issue 5 must-show: hold at the first control step after loss; a stale target moves nothing."""
    dt = 1e-3
    to_us = geometry.invert_transform(ROBOT_FROM_US)
    tip0 = KIN.tip_for_wrist(WRIST0)
    near = geometry.apply_transform(to_us, tip0 + np.array([8.0, 0.0, 0.0])) - np.array([0, 0, -5.0])
    far = geometry.apply_transform(to_us, tip0 + np.array([-10.0, 5.0, 0.0])) - np.array([0, 0, -5.0])
    for reason in ("lost", "stale"):
        s = _registered_servo()
        robot = SimulatedPhantom(wrist_mm=WRIST0)
        modes, wrists = [], []
        for k in range(800):
            t = k * dt
            if k % 40 == 0:
                if reason == "lost":
                    # valid until k = 80, then the tracker reports "lost" (k = 120, 160, ...)
                    pose = _target(near, t) if k <= 80 else _target(None, t, found=False)
                else:
                    # the pipeline freezes: one volume acquired at 0 s is delivered again and again,
                    # and at k = 520 a stale result claims the target is 11 mm elsewhere
                    pose = _target(far if k >= 520 else near, 0.0)
                s.add_target(pose, received_s=t, tracked_s=t)
            state = robot.read()
            out = s.command(t, state)
            modes.append(out.mode)
            wrists.append(robot.true_wrist_mm)
            robot.command_force(out.force_N)
            robot.advance(dt)
        modes, wrists = np.array(modes), np.array(wrists)
        # lost: the second consecutive lost result (max_missed_targets = 2) arrives at k = 160;
        # stale: the only volume is from t = 0, older than the 200 ms limit from k = 201
        k_hold = 160 if reason == "lost" else 201
        assert modes[k_hold - 1] == "tracking" and np.all(modes[k_hold:] == "hold"), reason
        # the robot brakes to the position where it was told to hold, and stays there
        held = wrists[k_hold]
        assert np.linalg.norm(wrists[-1] - held) < 0.3, reason
        # braking only: the near-critically damped hold stops the wrist within the distance it would
        # cover in 20 ms at the speed it had (the targets were 8 and 11 mm away)
        speed_mm_s = np.linalg.norm(wrists[k_hold] - wrists[k_hold - 1]) / dt
        assert speed_mm_s > 30.0, reason  # it was moving when tracking failed
        assert np.max(np.linalg.norm(wrists[k_hold:] - held, axis=1)) < 0.02 * speed_mm_s + 0.1, reason
        if reason == "stale":
            # the stale result claiming a new position (k = 520, the robot at rest by then) moved nothing
            assert np.max(np.linalg.norm(wrists[520:] - wrists[519], axis=1)) < 0.05


def test_dropout_keeps_the_last_target_but_max_missed_one_holds_at_once():
    s = _registered_servo()
    s.add_target(_target([0, 0, 40.0], 1.0), received_s=1.03, tracked_s=1.06)
    s.add_target(_target(None, 1.04, found=False), received_s=1.07, tracked_s=1.10)
    state = SimulatedPhantom(wrist_mm=WRIST0).read()
    assert s.command(1.11, state).mode == "tracking"
    strict = _registered_servo(max_missed_targets=1)
    strict.add_target(_target([0, 0, 40.0], 1.0), received_s=1.03, tracked_s=1.06)
    strict.add_target(_target(None, 1.04, found=False), received_s=1.07, tracked_s=1.10)
    assert strict.command(1.11, state).mode == "hold"


def test_feed_forward_uses_the_predictor_velocity_through_the_port():
    class Constant:
        def update(self, t_s, position_mm):
            self.p = np.asarray(position_mm, float)

        def observe_r_peak(self, t_s):
            pass

        def predict(self, t_s, *, now_s=None):
            return SimpleNamespace(position_mm=self.p, velocity_mm_s=np.array([10.0, 0.0, 0.0]), valid=True)

    s = _registered_servo(predictor=Constant())
    s.add_target(_target([0, 0, 40.0], 1.0), received_s=1.03, tracked_s=1.06)
    tip, v = s.desired_tip(1.07)
    w = KIN.wrist_for_tip(tip)
    state = SimpleNamespace(wrist_mm=w, velocity_mm_s=np.zeros(3))
    out = s.command(1.07, state)
    # at the goal, the force is kd times the wrist velocity that moves the tip at 10 mm/s
    h = 1e-4
    v_w = (KIN.wrist_for_tip(tip + [h, 0, 0]) - KIN.wrist_for_tip(tip - [h, 0, 0])) / (2 * h) * 10.0
    np.testing.assert_allclose(out.force_N, 0.005 * v_w, rtol=1e-4, atol=1e-9)
    assert math.isclose(float(np.linalg.norm(v_w)), 10.0 * 90.0 / 60.0, rel_tol=0.2)  # lever (L - a) / a


def test_bad_inputs():
    with pytest.raises(TypeError, match="kinematics"):
        UltrasoundServo("port")
    with pytest.raises(ValueError, match="tip_offset_us_mm"):
        UltrasoundServo(KIN, tip_offset_us_mm=(1.0, 2.0))
    with pytest.raises(ValueError, match="max_missed_targets"):
        UltrasoundServo(KIN, max_missed_targets=0)
