"""The prediction protocol shared by the predictor tests (see test_predict.py's docstring)."""

from __future__ import annotations

import numpy as np

from echoguide.robot.predict import make_predictor
from echoguide.sim.cardiac import CardiacRhythm
from echoguide.sim.motion import MitralMotion

LATENCY_S = 0.06
RATE_HZ = 25.0
NOISE_MM = 0.15


def simulate(name, *, bpm, variability=0.0, premature=0.0, seed=1, duration_s=20.0, h_s=0.09, drift_mm_s=None,
             systole_law=None, **kwargs):
    """Run a predictor on a simulated rhythm; returns (errors, target times, settled mask, rhythm, predictor).

    ``drift_mm_s``: (3,) velocity of a drift added to the motion (a probe sliding relative to the robot).
    ``systole_law``: the heart's ``(T60_s, exponent)`` (:func:`echoguide.sim.cardiac.systole_duration_s`).
    """
    rhythm = CardiacRhythm.generate(duration_s + 2.0, bpm=bpm, variability=variability,
                                    premature_beat_rate=premature, seed=seed, systole_law=systole_law)
    mitral = MitralMotion(rhythm)
    drift = np.zeros(3) if drift_mm_s is None else np.asarray(drift_mm_s, dtype=float)

    def truth(t):
        return mitral.displacement_mm(t) + np.multiply.outer(t, drift)
    rng = np.random.default_rng(seed + 100)
    t_meas = np.arange(0.0, duration_s, 1.0 / RATE_HZ) + rng.uniform(0.0, 1.0 / RATE_HZ)
    y_meas = truth(t_meas) + NOISE_MM * rng.standard_normal((len(t_meas), 3))
    peaks = rhythm.r_peaks_between(0.0, duration_s)
    now = np.arange(0.0, duration_s - 0.2, 0.005)
    events = sorted([(t + LATENCY_S, 0, i) for i, t in enumerate(t_meas)]
                    + [(r, 1, i) for i, r in enumerate(peaks)]
                    + [(t, 2, i) for i, t in enumerate(now)])
    predictor = make_predictor(name, **kwargs)
    pos = np.empty((len(now), 3))
    for _, kind, i in events:
        if kind == 0:
            predictor.update(t_meas[i], y_meas[i])
        elif kind == 1:
            predictor.observe_r_peak(peaks[i])
        else:
            pos[i] = predictor.predict(now[i] + h_s, now_s=now[i]).position_mm
    target_t = now + h_s
    err = np.linalg.norm(pos - truth(target_t), axis=1)
    settled = target_t >= max(5.0, peaks[0] + 5 * 60.0 / bpm)
    return err, target_t, settled, rhythm, predictor
