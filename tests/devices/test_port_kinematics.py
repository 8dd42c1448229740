"""Port kinematics: Eq. 4.14 and its inverse, instrument and wrist frames, Eq. 4.2 round trip."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide import geometry
from echoguide.robot import registration_sample
from echoguide.devices.port_kinematics import PortKinematics

KIN = PortKinematics(np.array([10.0, -20.0, 30.0]), 150.0, 0.7)


def test_tip_and_wrist_are_inverse_through_the_port():
    rng = np.random.default_rng(0)
    for _ in range(20):
        tip = KIN.port_mm + rng.normal(size=3) * 30.0
        w = KIN.wrist_for_tip(tip)
        assert np.linalg.norm(w - tip) == pytest.approx(150.0)
        # port, tip and wrist are collinear with the port between them
        assert np.linalg.norm(np.cross(w - KIN.port_mm, tip - KIN.port_mm)) < 1e-8
        np.testing.assert_allclose(KIN.tip_for_wrist(w), tip, atol=1e-9)


def test_frames_put_the_tip_at_the_origin_and_the_wrist_up_the_shaft():
    w = np.array([100.0, 50.0, -40.0])
    robot_from_instr = KIN.robot_from_instr(w)
    robot_from_wrist = KIN.robot_from_wrist(w)
    assert geometry.is_rigid(robot_from_instr) and geometry.is_rigid(robot_from_wrist)
    np.testing.assert_allclose(robot_from_instr[:3, 3], KIN.tip_for_wrist(w), atol=1e-9)
    np.testing.assert_allclose(robot_from_wrist[:3, 3], w, atol=1e-9)
    np.testing.assert_allclose(robot_from_instr[:3, 2], KIN.shaft_direction(w), atol=1e-12)
    assert float(geometry.roll_from_frame(robot_from_instr)) == pytest.approx(0.7)
    np.testing.assert_allclose(KIN.wrist_from_robot(w) @ robot_from_wrist, np.eye(4), atol=1e-9)


def test_registration_sample_of_exact_poses_is_the_true_registration():
    robot_from_us = geometry.make_transform(geometry.axis_angle_to_rotation(np.array([1.0, 2.0, 0.5]), 0.6),
                                            np.array([30.0, -70.0, 15.0]))
    for w in (np.array([100.0, 50.0, -40.0]), np.array([90.0, 60.0, -20.0])):
        us_from_instr = geometry.invert_transform(robot_from_us) @ KIN.robot_from_instr(w)
        np.testing.assert_allclose(registration_sample(us_from_instr, KIN.instr_from_wrist, KIN.wrist_from_robot(w)),
                                   robot_from_us, atol=1e-9)


def test_bad_inputs():
    with pytest.raises(ValueError, match="port_mm"):
        PortKinematics(np.array([1.0, 2.0]), 150.0)
    with pytest.raises(ValueError, match="shaft_length_mm"):
        PortKinematics(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="port"):
        KIN.shaft_direction(KIN.port_mm)

