"""Port kinematics, PD law, safety limits and watchdog, the simulated robot and its closed-loop bandwidth."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.experiments.response import closed_loop_response
from echoguide.robot import PDController, TargetCommand, wrist_target_mm
from echoguide.sim.robot import SimulatedPhantom


def test_port_kinematics_eq_4_14():
    p, port, L = np.array([10.0, -5.0, 60.0]), np.array([0.0, 0.0, 0.0]), 150.0
    w = wrist_target_mm(p, port, L)
    assert np.linalg.norm(w - p) == pytest.approx(L)
    # wrist, port and target are collinear with the port between them
    u = (port - p) / np.linalg.norm(port - p)
    np.testing.assert_allclose(np.cross(w - p, u), 0.0, atol=1e-9)
    assert np.dot(w - port, u) > 0
    with pytest.raises(ValueError, match="coincides"):
        wrist_target_mm(port, port, L)


def test_pd_law_eq_4_16_and_force_limit():
    c = PDController()
    out = c.force(0.0, [0.0, 0.0, 0.0], [10.0, 0.0, 0.0], TargetCommand(np.array([2.0, -1.0, 0.5]), 0.0))
    np.testing.assert_allclose(out.force_N, 0.22 * np.array([2.0, -1.0, 0.5]) - 0.005 * np.array([10.0, 0, 0]))
    assert out.mode == "tracking"
    big = c.force(0.0, np.zeros(3), np.zeros(3), TargetCommand(np.array([100.0, 0.0, 0.0]), 0.0))
    assert np.linalg.norm(big.force_N) == pytest.approx(c.max_force_N)
    assert big.force_N[0] > 0


def test_workspace_and_velocity_limits():
    c = PDController(workspace_min_mm=(-10, -10, -10), workspace_max_mm=(10, 10, 10), max_force_N=100.0)
    out = c.force(0.0, np.zeros(3), np.zeros(3), TargetCommand(np.array([50.0, 0.0, 0.0]), 0.0))
    np.testing.assert_allclose(out.force_N, [0.22 * 10.0, 0.0, 0.0])  # clamped to the box
    fast = c.force(0.0, np.zeros(3), np.array([0.0, 900.0, 0.0]), TargetCommand(np.array([5.0, 0, 0]), 0.0))
    assert fast.force_N[1] < 0 and fast.force_N[0] == 0.0  # braking only
    assert "speed" in fast.reason


def test_watchdog_holds_position_when_the_target_is_stale_or_lost():
    c = PDController(max_target_age_s=0.2)
    fresh = c.force(1.0, [1.0, 2.0, 3.0], np.zeros(3), TargetCommand(np.array([5.0, 2.0, 3.0]), 0.9))
    assert fresh.mode == "tracking"
    stale = c.force(1.25, [1.5, 2.0, 3.0], np.zeros(3), TargetCommand(np.array([5.0, 2.0, 3.0]), 0.9))
    assert stale.mode == "hold" and "old" in stale.reason
    np.testing.assert_allclose(stale.force_N, 0.0, atol=1e-12)  # holds where it is
    later = c.force(1.3, [1.6, 2.0, 3.0], np.zeros(3), TargetCommand(np.array([5.0, 2.0, 3.0]), 0.9))
    np.testing.assert_allclose(later.force_N, [0.22 * (1.5 - 1.6), 0.0, 0.0])  # back to the held point
    lost = c.force(1.4, [1.6, 2.0, 3.0], np.zeros(3), TargetCommand(np.array([5.0, 2.0, 3.0]), 1.39, valid=False))
    assert lost.mode == "hold" and "lost" in lost.reason
    assert c.force(1.5, [1.6, 2.0, 3.0], np.zeros(3), None).mode == "hold"


def test_simulated_robot_responds_to_force_with_quantised_encoders():
    r = SimulatedPhantom(mass_kg=0.2, encoder_mm=0.05, max_force_N=2.0)
    r.command_force([10.0, 0.0, -1.0])  # saturates at 2 N on x
    for _ in range(100):
        r.advance(0.001)
    s = r.read()
    # x = 0.5 a t^2 with a = 2 N / 0.2 kg = 10 m/s^2 -> 0.05 m = 50 mm after 0.1 s
    assert s.wrist_mm[0] == pytest.approx(50.0, abs=0.5)
    assert s.wrist_mm[2] == pytest.approx(-25.0, abs=0.5)
    assert np.allclose(s.wrist_mm / 0.05, np.round(s.wrist_mm / 0.05))
    with pytest.raises(ValueError, match="finite"):
        r.command_force([np.nan, 0.0, 0.0])


def test_closed_loop_bandwidth_is_7_hz_and_underdamped_as_fig_4_4():
    freqs = np.array([0.5, 2.0, 4.0, 5.0, 6.0, 6.5, 7.0, 7.5, 8.0, 10.0])
    r = closed_loop_response(freqs)
    assert abs(r.gain_db[0]) < 0.5  # follows slow targets
    # README / thesis: 7 Hz, so 6.5-7.5 Hz at that rounding (7.08 Hz measured, 2026-12-18; deterministic)
    assert r.bandwidth_hz() == pytest.approx(7.0, abs=0.5), r.gain_db
    assert r.peak_db > 1.0  # resonance peak: underdamped


def test_command_watchdog_brakes_the_plant_when_commands_stop():
    # Ground truth: 0.5 N on 0.228 kg for 50 ms gives 110 mm/s; a stalled host that leaves that
    # force on for another 188 ms would add ~63 mm. The watchdog (20 ms) lets the commanded force
    # act for at most 20 ms more, then brakes to rest within the 8.5 N saturation.
    free, guarded = SimulatedPhantom(), SimulatedPhantom(command_timeout_s=0.02)
    for robot in (free, guarded):
        for _ in range(50):
            robot.command_force([0.5, 0.0, 0.0])
            robot.advance(0.001)
    x_free, x_guarded = free.true_wrist_mm[0], guarded.true_wrist_mm[0]
    free.advance(0.188)
    guarded.advance(0.188)
    assert free.true_wrist_mm[0] - x_free > 50.0
    moved = guarded.true_wrist_mm[0] - x_guarded
    v0 = 1000.0 * 0.5 / 0.228 * 0.05  # mm/s at the stall
    # at most the 20 ms of commanded force (one 18.8 ms substep here) at v0 and the stop from v0 + a h
    assert 0.0 < moved < v0 * 0.0188 + 0.5 * 2193.0 * 0.0188**2 + 2.0
    assert np.allclose(guarded._v_mm_s, 0.0, atol=1e-9) and guarded.watchdog_trips == 1
    # a new command re-arms the controller: the force acts again, and a later silence trips it again
    guarded.command_force([0.5, 0.0, 0.0])
    guarded.advance(0.001)
    assert guarded._v_mm_s[0] > 0.0
    guarded.advance(0.05)
    assert guarded.watchdog_trips == 2


def test_command_watchdog_never_trips_while_commands_arrive_in_time():
    a, b = SimulatedPhantom(), SimulatedPhantom(command_timeout_s=0.005)
    for k in range(300):
        f = [np.sin(0.05 * k), 0.2, -0.1]
        for robot in (a, b):
            robot.command_force(f)
            robot.advance(0.001)
    assert b.watchdog_trips == 0 and np.array_equal(a.true_wrist_mm, b.true_wrist_mm)
    with pytest.raises(ValueError):
        SimulatedPhantom(command_timeout_s=0.0)
