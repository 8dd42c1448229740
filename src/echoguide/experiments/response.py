"""Closed-loop frequency response of a controller and a simulated robot (thesis Fig. 4.4).

Each frequency drives the wrist target with a small sinusoid along one axis
(the loop stays linear: no force saturation), runs the 1 kHz loop for a few
periods after the transient, and fits a sine to the wrist's true position to
get the gain and phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.robot.control import PDController, TargetCommand
from echoguide.sim.robot import SimulatedPhantom

__all__ = ["FrequencyResponse", "closed_loop_response"]


@dataclass(frozen=True)
class FrequencyResponse:
    """Gain (dB) and phase (deg) of wrist position over target position at each frequency."""

    frequency_hz: np.ndarray
    gain_db: np.ndarray
    phase_deg: np.ndarray

    def bandwidth_hz(self) -> float:
        """First frequency where the gain falls below -3 dB (linear interpolation); nan if never."""
        g = self.gain_db
        below = np.flatnonzero(g < -3.0)
        if below.size == 0 or below[0] == 0:
            return math.nan
        i = below[0]
        f0, f1, g0, g1 = self.frequency_hz[i - 1], self.frequency_hz[i], g[i - 1], g[i]
        return float(f0 + (f1 - f0) * (-3.0 - g0) / (g1 - g0))

    @property
    def peak_db(self) -> float:
        return float(self.gain_db.max())


def closed_loop_response(frequency_hz, *, plant: dict | None = None, controller: dict | None = None,
                         amplitude_mm: float = 0.5, control_hz: float = 1000.0, periods: int = 6,
                         on_frequency=None) -> FrequencyResponse:
    """Simulate the PD loop against sinusoidal targets; see the module docstring.

    ``on_frequency(f_hz)``: called after each frequency is done (progress).
    """
    freqs = np.asarray(frequency_hz, dtype=float).reshape(-1)
    if np.any(freqs <= 0) or not np.all(np.isfinite(freqs)):
        raise ValueError("frequency_hz must be positive and finite")
    dt = 1.0 / control_hz
    gains, phases = [], []
    for f in freqs:
        robot = SimulatedPhantom(**(plant or {}))
        ctrl = PDController(**(controller or {}))
        settle = max(0.5, 3.0 / f)
        n_total = int(round((settle + periods / f) / dt))
        n_settle = int(round(settle / dt))
        t = np.arange(n_total) * dt
        out = np.empty(n_total)
        for k in range(n_total):
            state = robot.read()
            r = amplitude_mm * math.sin(2 * math.pi * f * t[k])
            cmd = ctrl.force(t[k], state.wrist_mm, state.velocity_mm_s,
                             TargetCommand(np.array([r, 0.0, 0.0]), t[k]))
            robot.command_force(cmd.force_N)
            robot.advance(dt)
            out[k] = robot.true_wrist_mm[0]
        ts, ys = t[n_settle:], out[n_settle:]
        A = np.column_stack([np.sin(2 * math.pi * f * ts), np.cos(2 * math.pi * f * ts), np.ones_like(ts)])
        (a, b, _), *_ = np.linalg.lstsq(A, ys, rcond=None)
        gains.append(20 * math.log10(math.hypot(a, b) / amplitude_mm))
        phases.append(math.degrees(math.atan2(b, a)))
        if on_frequency is not None:
            on_frequency(float(f))
    return FrequencyResponse(freqs, np.asarray(gains), np.asarray(phases))
