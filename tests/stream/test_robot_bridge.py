"""The robot bridge over OpenIGTLink against a simulated robot server in another process.

Set points go out as TRANSFORM ``TargetPose``, the pose comes back as ``CurrentPose``. When the set
points stop (the sender stalls, or the link drops) the robot's watchdog must brake the wrist within
25 ms of the last set point it applied: asserted on the robot's own log, in its plant time, never
on the test's clock.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from echoguide.devices import PositionRobot, RobotLinkError
from echoguide.runtime.sim_robot_server import SimulatedRobotServer
from echoguide.stream.robot_bridge import IgtlRobot, parse_robot_spec
from wait_support import wait_until

WAIT_S = 60.0  # every wait ends as soon as its condition holds
GOAL_MM = np.array([12.0, -4.0, 6.0])


def _wait_for(cond, what):
    return wait_until(cond, what, WAIT_S)


class _Commander:
    """Stands in for the 1 kHz control loop: sends ``goal`` until told to stop (the stall)."""

    def __init__(self, robot, goal):
        self.robot, self.goal = robot, goal
        self.halt = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.halt.is_set():
            self.robot.command_wrist(self.goal)
            time.sleep(0.001)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.halt.set()
        self.thread.join(5.0)


def _assert_braked_within_25_ms(server):
    log = _wait_for(lambda: (lambda g: g if g["braking"] and g["brake_started_s"] is not None
                             and g["brake_started_s"] > (g["last_set_point_s"] or 0) else None)(server.log()),
                    "the robot's watchdog braking")
    gap = log["brake_started_s"] - log["last_set_point_s"]
    assert 0.025 - 2e-4 <= gap <= 0.025 + 1e-9, gap  # 25 ms after the last set point, to the plant's substep
    # and the wrist comes to rest, and stays there
    rest = _wait_for(lambda: (lambda g: g if np.all(np.asarray(g["velocity_mm_s"]) == 0.0) else None)(server.log()),
                     "the wrist at rest")
    later = _wait_for(lambda: (lambda g: g if g["t_s"] > rest["t_s"] + 0.1 else None)(server.log()), "time passing")
    np.testing.assert_array_equal(later["wrist_mm"], rest["wrist_mm"])
    assert later["watchdog_trips"] >= 1


@pytest.fixture
def server():
    with SimulatedRobotServer(wrist0_mm=(0.0, 0.0, 0.0)) as s:
        yield s


@pytest.mark.realtime
def test_robot_follows_set_points_and_brakes_when_the_sender_stalls(server):
    robot = IgtlRobot("127.0.0.1", server.port)
    assert isinstance(robot, PositionRobot)
    try:
        robot.start(0.0)  # waits for the first pose
        with _Commander(robot, GOAL_MM):
            # the robot's controller takes the wrist to the set point: read back over the link
            _wait_for(lambda: np.linalg.norm(robot.read().wrist_mm - GOAL_MM) < 0.1
                      and np.linalg.norm(robot.read().velocity_mm_s) < 5.0, "the wrist on its set point")
            assert server.log()["set_points"] > 50
        # the sender stalled (the link is up, no set point comes): the watchdog brakes
        _assert_braked_within_25_ms(server)
    finally:
        robot.close()


@pytest.mark.realtime
def test_robot_brakes_when_the_link_drops_mid_move(server):
    robot = IgtlRobot("127.0.0.1", server.port, stale_after_s=0.1)
    try:
        robot.start(0.0)
        with _Commander(robot, GOAL_MM):
            _wait_for(lambda: np.linalg.norm(robot.read().velocity_mm_s) > 20.0, "the wrist moving")
            robot.close()  # the link drops while the loop goes on commanding (posts into nothing)
            _assert_braked_within_25_ms(server)
            # this side notices: no pose for longer than stale_after_s
            with pytest.raises(RobotLinkError, match="silent|no pose"):
                _wait_for(lambda: robot.read() is None, "read() to raise")
        log = server.log()
        assert np.linalg.norm(np.asarray(log["wrist_mm"]) - GOAL_MM) > 0.5  # stopped short of the set point
    finally:
        robot.close()


def test_robot_spec_parsing():
    assert parse_robot_spec("igtl://10.0.0.2:18945") == ("10.0.0.2", 18945)
    assert parse_robot_spec("igtl://:18944") == ("127.0.0.1", 18944)
    for bad in ("tcp://x:1", "igtl://x:1?listen", "igtl://x:99999"):
        with pytest.raises(ValueError):
            parse_robot_spec(bad)
