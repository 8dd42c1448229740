"""Model-based feed-forward (issue 18 item 2): identification, tracking, fallback, robustness.

The plants are :class:`echoguide.sim.robot.SimulatedPhantom` instances with stated parameters; the
controller never reads them, it identifies them from its own commanded forces and encoder readings.
Trajectories are smooth sums of sines (1.1-3.3 Hz, 5 mm), within the heart motion's band.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide.robot.control import PDController, TargetCommand
from echoguide.robot.feedforward import FEEDFORWARD_LEAD_S, FeedForwardController, PlantIdentifier, PlantModel, identify_plant
from echoguide.sim.robot import SimulatedPhantom

_FREQS = ((1.1, 3.0, 0.0), (2.3, 1.5, 0.7), (3.3, 0.6, 1.9))  # Hz, mm amplitude, phase


def _trajectory(t, axis_scale=(1.0, 0.7, -0.5)):
    p = np.zeros(3)
    v = np.zeros(3)
    a = np.zeros(3)
    for f, amp, ph in _FREQS:
        w = 2 * math.pi * f
        s, c = math.sin(w * t + ph), math.cos(w * t + ph)
        p += amp * s * np.asarray(axis_scale)
        v += amp * w * c * np.asarray(axis_scale)
        a += -amp * w * w * s * np.asarray(axis_scale)
    return p, v, a


def _run(plant, controller, duration_s, *, predicted=True, dt=1e-3, lead_s=FEEDFORWARD_LEAD_S):
    """Servo the plant along the trajectory; returns t, true position, desired position, forces, encoder.

    ``predicted``: the command is the exact trajectory ``lead_s`` ahead, with its acceleration (a
    perfect predictor asked as the servo asks it); else the trajectory now with its velocity only.
    """
    n = int(round(duration_s / dt))
    t_log = np.arange(n) * dt
    x_true, x_des, forces, enc = (np.empty((n, 3)) for _ in range(4))
    for k in range(n):
        t = k * dt
        p, v, a = _trajectory(t + lead_s) if predicted else _trajectory(t)
        state = plant.read()
        cmd = TargetCommand(p, t, velocity_mm_s=v, acceleration_mm_s2=a if predicted else None)
        p = _trajectory(t)[0]
        out = controller.force(t, state.wrist_mm, state.velocity_mm_s, cmd)
        plant.command_force(out.force_N)
        x_true[k], x_des[k], forces[k], enc[k] = plant.true_wrist_mm, p, out.force_N, state.wrist_mm
        plant.advance(dt)
    return t_log, x_true, x_des, forces, enc


def test_identification_recovers_mass_and_damping_from_a_recorded_response():
    mass, damping_N_s_per_m = 0.30, 3.0  # damping 0.003 N/(mm/s): time constant m/b = 0.1 s
    plant = SimulatedPhantom(mass_kg=mass, damping_N_s_per_m=damping_N_s_per_m, encoder_mm=0.02)
    t, _, _, forces, enc = _run(plant, PDController(), 6.0, predicted=False)
    model = identify_plant(t, enc, forces)
    assert np.all(model.valid)
    np.testing.assert_allclose(model.mass_kg, mass, rtol=0.10)
    np.testing.assert_allclose(model.damping_N_per_mm_s, damping_N_s_per_m / 1000.0, rtol=0.10)


def test_identification_of_an_unexcited_axis_is_not_valid():
    plant = SimulatedPhantom(encoder_mm=0.02)
    ident = PlantIdentifier()
    ctl = PDController()
    for k in range(3000):  # hold still: no excitation
        s = plant.read()
        out = ctl.force(k * 1e-3, s.wrist_mm, s.velocity_mm_s, TargetCommand(np.zeros(3), k * 1e-3))
        ident.update(k * 1e-3, s.wrist_mm, out.force_N)
        plant.command_force(out.force_N)
        plant.advance(1e-3)
    assert not np.any(ident.model().valid)


def test_feedforward_with_a_perfect_prediction_tracks_within_0p05_mm():
    plant = SimulatedPhantom(encoder_mm=0.0)  # noise-free encoders
    t, x, xd, _, _ = _run(plant, FeedForwardController(), 8.0)
    late = t >= 4.0  # after the identification has converged
    err = np.linalg.norm(x[late] - xd[late], axis=1)
    assert err.max() <= 0.05, err.max()
    # the thesis' PD with velocity feed-forward on the same trajectory is far off (the point of the model)
    plant = SimulatedPhantom(encoder_mm=0.0)
    t, x, xd, _, _ = _run(plant, PDController(), 8.0, predicted=False)
    assert np.linalg.norm(x[late] - xd[late], axis=1).max() > 10 * 0.05


def test_stale_prediction_falls_back_to_holding_position():
    ctl = FeedForwardController(model=PlantModel(np.full(3, 0.228), np.zeros(3), np.ones(3, bool), np.ones(3)))
    x = np.array([1.0, 2.0, 3.0])
    big_a = np.array([5e4, 0.0, 0.0])
    out = ctl.force(1.0, x, np.zeros(3), TargetCommand(x + 1.0, 0.5, velocity_mm_s=np.ones(3),
                                                      acceleration_mm_s2=big_a))  # 500 ms old
    assert out.mode == "hold"
    np.testing.assert_allclose(out.wrist_goal_mm, x)
    np.testing.assert_allclose(out.force_N, 0.0, atol=1e-12)  # at the held point, at rest: no force at all
    lost = ctl.force(1.001, x + 0.1, np.zeros(3), TargetCommand(x + 1.0, 1.0, valid=False,
                                                                acceleration_mm_s2=big_a))
    assert lost.mode == "hold"
    np.testing.assert_allclose(lost.force_N, ctl.kp * (x - (x + 0.1)), atol=1e-12)  # PD onto the held point
    fresh = ctl.force(1.002, x, np.zeros(3), TargetCommand(x, 1.0, velocity_mm_s=np.zeros(3),
                                                           acceleration_mm_s2=big_a))
    assert fresh.mode == "tracking"
    assert np.linalg.norm(fresh.force_N) == pytest.approx(ctl.max_force_N)  # the force limit still applies


@pytest.mark.slow
@pytest.mark.parametrize("case", ["mass-0.5x", "mass-2x", "coulomb", "delay-2ms"])
def test_feedforward_stays_stable_when_the_robot_is_not_the_model(case):
    kw = {"mass-0.5x": {"mass_kg": 0.114}, "mass-2x": {"mass_kg": 0.456},
          "coulomb": {"coulomb_N": 0.1}, "delay-2ms": {"command_delay_s": 0.002}}[case]
    plant = SimulatedPhantom(encoder_mm=0.02, **kw)
    t, x, xd, f, _ = _run(plant, FeedForwardController(), 12.0)
    err = np.linalg.norm(x - xd, axis=1)
    mid, late = (t >= 4.0) & (t < 8.0), t >= 8.0
    rms = lambda m: float(np.sqrt(np.mean(err[m] ** 2)))  # noqa: E731
    # bounded and not growing: the last 4 s no worse than the 4 s before, and well inside the stroke
    assert rms(late) <= 1.2 * rms(mid) + 0.02
    assert err[late].max() < 1.0
    # and no worse than the thesis' PD with velocity feed-forward on the same plant
    plant = SimulatedPhantom(encoder_mm=0.02, **kw)
    t, x, xd, _, _ = _run(plant, PDController(), 12.0, predicted=False)
    assert rms(late) < float(np.sqrt(np.mean(np.linalg.norm(x - xd, axis=1)[late] ** 2)))
