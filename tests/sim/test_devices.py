"""The simulator's devices behind the device interfaces: the EKG and the robot paced on the host clock."""

from __future__ import annotations

import time

import numpy as np
import pytest

from echoguide.devices import EkgSource, Robot
from echoguide.sim.ekg import SimulatedEkg
from echoguide.sim.robot import PacedRobot, SimulatedPhantom


def test_simulated_ekg_reports_each_past_peak_once_on_the_host_clock():
    ekg = SimulatedEkg([-0.5, 0.4, 1.4, 2.4, 1e6], delay_s=0.1)
    assert isinstance(ekg, EkgSource)
    with pytest.raises(RuntimeError, match="start"):
        ekg.poll()
    epoch = time.perf_counter() - 2.0  # the loop started 2 s ago: peaks up to 1.9 s are due
    ekg.start(epoch)
    got = ekg.poll()
    np.testing.assert_allclose(np.asarray(got) - epoch, [0.4, 1.4], atol=1e-9)  # not the one before time 0
    assert ekg.poll() == ()  # each once
    with pytest.raises(ValueError, match="increasing"):
        SimulatedEkg([1.0, 0.5])
    with pytest.raises(ValueError, match="delay_s"):
        SimulatedEkg([1.0], delay_s=-0.1)


def test_paced_robot_integrates_the_host_clock_and_its_watchdog_brakes_a_silent_loop():
    plant = SimulatedPhantom(wrist_mm=(0.0, 0.0, 0.0), command_timeout_s=0.025)
    robot = PacedRobot(plant)
    assert isinstance(robot, Robot) and robot.command_timeout_s == 0.025
    with pytest.raises(RuntimeError, match="start"):
        robot.read()
    epoch = time.perf_counter()
    robot.start(epoch)
    robot.command_force([2.0, 0.0, 0.0])
    # a loop that then falls silent for a second, read every 5 ms of host clock (the epoch set back 5 ms a read)
    for _ in range(200):
        robot._epoch_s -= 0.005
        state = robot.read()
    # the plant's time is the host clock's since the epoch, and the reading is stamped on the host clock
    assert state.t_s == pytest.approx(robot._epoch_s + plant._t_s, abs=1e-9)
    assert plant._t_s >= 1.0
    # the watchdog took over 25 ms after the command and braked the wrist to rest: 2 N on 0.228 kg for
    # 25 ms moves it 2.7 mm (at 219 mm/s), the 8.5 N brake stops it within 0.7 mm more; open loop: 4.4 m
    assert robot.watchdog_trips == 1
    assert np.all(state.velocity_mm_s == 0.0)
    assert 2.5 < robot.true_wrist_mm[0] < 4.0
    with pytest.raises(TypeError, match="SimulatedPhantom"):
        PacedRobot(object())


def test_paced_robot_never_commanded_holds_still_without_a_watchdog_trip():
    """Before the loop's first command (threads still starting) the arm is held: no trip is counted."""
    plant = SimulatedPhantom(wrist_mm=(1.0, 2.0, 3.0), command_timeout_s=0.025)
    robot = PacedRobot(plant)
    robot.start(time.perf_counter() - 0.5)  # the first reading comes 0.5 s after the clock started
    state = robot.read()
    assert robot.watchdog_trips == 0 and plant._t_s >= 0.5
    np.testing.assert_array_equal(robot.true_wrist_mm, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(state.velocity_mm_s, 0.0)
    robot.command_force([1.0, 0.0, 0.0])  # from the first command on, the plant moves and its watchdog counts
    for _ in range(10):
        robot._epoch_s -= 0.001
        robot.read()
    assert robot.true_wrist_mm[0] > 1.0 and robot.watchdog_trips == 0
