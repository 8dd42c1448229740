"""Motion predictors against the simulator's own rhythm and mitral motion (issue 6).

Protocol: a CardiacRhythm drives MitralMotion (PC frame, ~14 mm peak-to-peak
along PC1); the target is sampled at 25 Hz with 0.15 mm Gaussian noise and
each measurement is delivered 60 ms after its acquisition time; R-peaks are
delivered when they occur. Every 5 ms of wall time ``now`` the predictor is
asked for ``now + h`` and compared with the true position there. Errors are
3-D distances, evaluated after convergence (5 s and 5 beats).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from echoguide.robot.predict import (
    PREDICTORS,
    EKGAidedFourier,
    FourierEKF,
    NoPrediction,
    Prediction,
    Predictor,
    make_predictor,
)
from echoguide.sim.cardiac import CardiacRhythm
from echoguide.sim.motion import MitralMotion
from predict_support import LATENCY_S, NOISE_MM, RATE_HZ
from predict_support import simulate as _simulate

@functools.cache
def _errors(name, bpm, variability=0.0, premature=0.0, seed=1, duration_s=20.0, h_s=0.09, drift_mm_s=None):
    err, target_t, settled, rhythm, _ = _simulate(name, bpm=bpm, variability=variability, premature=premature,
                                                  seed=seed, duration_s=duration_s, h_s=h_s, drift_mm_s=drift_mm_s)
    return err, target_t, settled, rhythm


def _rms_max(name, bpm, **kw):
    err, _, settled, _ = _errors(name, bpm, **kw)
    e = err[settled]
    return float(np.sqrt(np.mean(e**2))), float(e.max())


# --------------------------------------------------------------------------
# accuracy, regular rhythm

# Measured (20 s, seed 1, h = 90 ms): rms / max in mm, at 60 / 90 / 120 bpm
#   none         7.64/13.7   8.83/13.9   9.80/14.9
#   fourier-ekf  0.25/0.93   0.27/1.09   0.32/1.38
#   ekg-fourier  0.24/0.80   0.26/1.05   0.29/1.66
REGULAR_RMS_MM = {60: 0.35, 90: 0.35, 120: 0.45}
REGULAR_MAX_MM = {60: 1.5, 90: 1.8, 120: 3.0}


@pytest.mark.parametrize("bpm", [60, 90, 120])
@pytest.mark.parametrize("name", ["fourier-ekf", "ekg-fourier"])
def test_regular_rhythm_prediction_cancels_the_latency(name, bpm):
    rms, mx = _rms_max(name, bpm)
    rms_none, _ = _rms_max("none", bpm)
    assert rms_none > 7.0  # 150 ms behind a ~14 mm stroke
    assert rms <= REGULAR_RMS_MM[bpm], (rms, mx)
    assert mx <= REGULAR_MAX_MM[bpm], (rms, mx)
    assert rms < 0.06 * rms_none


@pytest.mark.parametrize("name", ["fourier-ekf", "ekg-fourier"])
def test_prediction_locks_on_motion_that_drifts(name):
    # a probe sliding 1 mm/s relative to the robot carries the whole motion with it: the start-up
    # fit takes the trend out (fourier-ekf fitted the ramp as motion before: 12 mm RMS, worse than
    # no prediction) and the mean position follows it as a random walk, which lags the ramp.
    # Measured: fourier-ekf 0.56 / 1.71 mm, ekg-fourier 0.50 / 1.16 mm (RMS / max); none 7.6 mm RMS
    rms, mx = _rms_max(name, 60, drift_mm_s=(0.6, 0.0, 0.8))
    rms_none, _ = _rms_max("none", 60, drift_mm_s=(0.6, 0.0, 0.8))
    assert rms <= 0.6 and rms < 0.1 * rms_none, (rms, mx)
    assert mx <= 2.0, (rms, mx)


@pytest.mark.parametrize("h_s", [0.03, 0.06, 0.1])
def test_horizon_is_free_per_call(h_s):
    # the same predictor serves any horizon: it is set by the caller per call
    rms, _ = _rms_max("ekg-fourier", 60, h_s=h_s)
    assert rms <= 0.35


# --------------------------------------------------------------------------
# irregular rhythm

def test_irregular_rhythm_error_is_bounded_and_far_below_the_baseline():
    # 10 % RR variability and 5 % premature beats. A beat's systole follows the
    # preceding RR (known at its R-peak), but the diastole of a coupling beat
    # that a premature R-peak cuts short is squeezed before that R-peak comes,
    # which no causal predictor can see. Measured (30 s at 60 bpm, open loop,
    # 150 ms horizon), seeds 1 and 2: rms 0.65 / 0.92 mm, max 3.96 / 8.40 mm
    # (none: rms 7.57 / 7.61, max 13.86 / 13.85) -- helper measurement after the
    # systole change, 2026-12-15.
    for seed in (1, 2):
        err, _, settled, _ = _errors("ekg-fourier", 60, variability=0.1, premature=0.05, seed=seed, duration_s=30.0)
        e = err[settled]
        rms, mx = float(np.sqrt(np.mean(e**2))), float(e.max())
        none_err, _, _, _ = _errors("none", 60, variability=0.1, premature=0.05, seed=seed, duration_s=30.0)
        rms_none = float(np.sqrt(np.mean(none_err[settled] ** 2)))
        assert rms <= 1.5, (seed, rms, mx)
        assert mx <= 12.0, (seed, rms, mx)
        assert rms < 0.2 * rms_none


@pytest.mark.parametrize("bpm", [60, 90, 120])
def test_recovers_within_two_beats_of_a_premature_beat(bpm):
    # premature beats only (seed 1 has isolated ones): the second beat after the
    # compensatory pause is back to the regular-rhythm error level
    err, target_t, settled, rhythm = _errors("ekg-fourier", bpm, premature=0.05, seed=1, duration_s=40.0)
    peaks = rhythm.r_peaks_s
    premature = np.flatnonzero(rhythm.premature)
    checked = 0
    for k in premature:
        if k + 3 >= len(peaks) or peaks[k - 1] < 5.0 or np.any(rhythm.premature[k + 1 : k + 4]):
            continue
        in_beat = (target_t >= peaks[k + 2]) & (target_t < peaks[k + 3]) & settled
        if in_beat.any():
            assert err[in_beat].max() <= REGULAR_MAX_MM[bpm], (k, err[in_beat].max())
            checked += 1
    assert checked >= 1


def test_fourier_ekf_follows_a_slow_heart_rate_change():
    # a drifting rate (60 -> 75 bpm over 20 s) without EKG: the EKF tracks the frequency
    r = [0.0]
    while r[-1] < 22.0:
        bpm = 60.0 + 15.0 * min(r[-1], 20.0) / 20.0
        r.append(r[-1] + 60.0 / bpm)
    rhythm = CardiacRhythm(np.array(r))
    motion = MitralMotion(rhythm)
    rng = np.random.default_rng(3)
    p = FourierEKF()
    errs = []
    for t in np.arange(0.01, 20.0, 0.04):
        p.update(t, motion.displacement_mm(t) + NOISE_MM * rng.standard_normal(3))
        now = t + LATENCY_S
        if t > 6.0:
            errs.append(np.linalg.norm(p.predict(now + 0.09).position_mm - motion.displacement_mm(now + 0.09)))
    assert math.sqrt(np.mean(np.square(errs))) < 0.6


# --------------------------------------------------------------------------
# interface and behaviour


def test_no_prediction_is_exactly_the_newest_measurement():
    p = make_predictor("none")
    assert isinstance(p, NoPrediction) and p.name == "none"
    first = p.predict(0.0)
    assert not first.valid and np.all(np.isnan(first.position_mm))
    assert p.update(1.0, [1.0, 2.0, 3.0])
    assert p.update(1.04, np.array([1.5, 2.0, 3.0]))
    assert not p.update(1.02, [9.0, 9.0, 9.0])  # older than the newest: dropped
    for t in (1.04, 1.2, 5.0):
        pred = p.predict(t)
        assert isinstance(pred, Prediction) and pred.valid and pred.t_s == t
        np.testing.assert_array_equal(pred.position_mm, [1.5, 2.0, 3.0])
        np.testing.assert_array_equal(pred.velocity_mm_s, 0.0)
        np.testing.assert_array_equal(pred.acceleration_mm_s2, 0.0)
    assert p.observe_r_peak(1.1) is False
    p.reset()
    assert not p.predict(2.0).valid


def test_factory_and_names():
    assert PREDICTORS == ("none", "fourier-ekf", "ekg-fourier")
    for name, cls in zip(PREDICTORS, (NoPrediction, FourierEKF, EKGAidedFourier)):
        p = make_predictor(name)
        assert isinstance(p, cls) and isinstance(p, Predictor) and p.name == name
    assert make_predictor("fourier-ekf", n_harmonics=4).n_harmonics == 4
    with pytest.raises(ValueError, match="name"):
        make_predictor("kalman")
    with pytest.raises(TypeError, match="name"):
        make_predictor(3)
    with pytest.raises(TypeError):
        make_predictor("none", n_harmonics=3)


@pytest.mark.parametrize("name", PREDICTORS)
def test_input_validation(name):
    p = make_predictor(name)
    with pytest.raises(TypeError, match="t_s"):
        p.update("1.0", [0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="t_s"):
        p.update(True, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="t_s"):
        p.update(math.nan, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="position_mm"):
        p.update(1.0, [0.0, 0.0])
    with pytest.raises(ValueError, match="position_mm"):
        p.update(1.0, [0.0, math.inf, 0.0])
    with pytest.raises(TypeError, match="position_mm"):
        p.update(1.0, ["a", "b", "c"])
    with pytest.raises(ValueError, match="t_s"):
        p.predict(math.inf)
    with pytest.raises(TypeError, match="t_s"):
        p.predict(None)
    with pytest.raises(ValueError, match="t_s"):
        p.observe_r_peak(math.nan)


def test_constructor_validation():
    with pytest.raises(ValueError, match="n_harmonics"):
        FourierEKF(n_harmonics=0)
    with pytest.raises(TypeError, match="n_harmonics"):
        FourierEKF(n_harmonics=2.5)
    with pytest.raises(ValueError, match="measurement_noise_mm"):
        FourierEKF(measurement_noise_mm=-0.1)
    with pytest.raises(ValueError, match="gate"):
        EKGAidedFourier(gate=0.0)
    with pytest.raises(ValueError, match="systole_s_at_60bpm"):
        EKGAidedFourier(systole_s_at_60bpm=0.9)
    EKGAidedFourier(systole_s_at_60bpm=None)  # phase linear in the time since the R-peak


def _feed(p, motion, rhythm, t_end, rng, *, t_start=0.0, outlier_at=None):
    """Feed measurements (and R-peaks, in wall-time order) up to wall time t_end."""
    t_meas = np.arange(t_start + 0.013, t_end - LATENCY_S, 1.0 / RATE_HZ)
    peaks = rhythm.r_peaks_between(t_start, t_end)
    events = sorted([(t + LATENCY_S, 0, t) for t in t_meas] + [(r, 1, r) for r in peaks])
    accepted = {}
    for _, kind, t in events:
        if kind == 1:
            p.observe_r_peak(t)
            continue
        y = motion.displacement_mm(t) + NOISE_MM * rng.standard_normal(3)
        if outlier_at is not None and abs(t - outlier_at) < 0.02:
            y = y + np.array([8.0, -6.0, 5.0])
        accepted[t] = p.update(t, y)
    return t_meas, accepted


@pytest.mark.parametrize("name", ["fourier-ekf", "ekg-fourier"])
def test_fallback_until_converged_and_after_a_gap(name):
    rhythm = CardiacRhythm.generate(20.0, bpm=72, seed=4)
    motion = MitralMotion(rhythm)
    rng = np.random.default_rng(0)
    p = make_predictor(name)
    assert not p.predict(0.0).valid
    t_meas, _ = _feed(p, motion, rhythm, 0.5, rng)
    early = p.predict(0.6)
    assert not early.valid  # not converged: the newest measurement
    np.testing.assert_allclose(early.position_mm, motion.displacement_mm(t_meas[-1]), atol=5 * NOISE_MM)
    np.testing.assert_array_equal(early.velocity_mm_s, 0.0)
    _feed(p, motion, rhythm, 8.0, rng, t_start=0.5)
    assert p.locked and p.predict(8.05).valid
    # a 2 s dropout: past max_gap_s the prediction falls back to the newest measurement
    late = p.predict(9.2)
    assert not late.valid
    # and the model re-acquires afterwards
    _feed(p, motion, rhythm, 18.0, rng, t_start=10.0)
    pred = p.predict(18.05)
    assert pred.valid
    assert np.linalg.norm(pred.position_mm - motion.displacement_mm(18.05)) < 1.5


@pytest.mark.parametrize("name", ["fourier-ekf", "ekg-fourier"])
def test_outlier_is_gated(name):
    rhythm = CardiacRhythm.generate(12.0, bpm=60, seed=5)
    motion = MitralMotion(rhythm)
    rng = np.random.default_rng(1)
    p = make_predictor(name)
    t_meas, accepted = _feed(p, motion, rhythm, 10.0, rng, outlier_at=8.5)
    bad = [t for t in t_meas if abs(t - 8.5) < 0.02]
    assert bad and not any(accepted[t] for t in bad)
    err = [np.linalg.norm(p.predict(t).position_mm - motion.displacement_mm(t)) for t in np.arange(10.0, 10.1, 0.01)]
    assert max(err) < 1.0


def test_predict_is_deterministic_and_velocity_is_the_derivative():
    rhythm = CardiacRhythm.generate(12.0, bpm=80, seed=6)
    motion = MitralMotion(rhythm)
    now = float(rhythm.r_peaks_between(9.0, 10.0)[0]) + 0.02  # within a beat, away from the R-peak's phase reset
    preds = []
    for _ in range(2):
        p = make_predictor("ekg-fourier")
        _feed(p, motion, rhythm, now, np.random.default_rng(2))
        preds.append(p)
    ts = np.arange(now, now + 0.3, 0.001)
    a = [preds[0].predict(t, now_s=now) for t in ts]
    b = [preds[1].predict(t, now_s=now) for t in ts]
    again = [preds[0].predict(t, now_s=now) for t in ts]
    for x, y, z in zip(a, b, again):
        np.testing.assert_array_equal(x.position_mm, y.position_mm)
        np.testing.assert_array_equal(x.velocity_mm_s, z.velocity_mm_s)
    pos = np.array([x.position_mm for x in a])
    vel = np.array([x.velocity_mm_s for x in a])
    fd = np.gradient(pos, ts, axis=0)
    inner = slice(2, -2)
    assert np.max(np.abs(fd[inner] - vel[inner])) < 0.05 * np.max(np.abs(vel)) + 1.0
    # and it matches the true velocity reasonably well (useful for feed-forward)
    true_v = motion.velocity_mm_s(ts)
    assert np.sqrt(np.mean((vel - true_v) ** 2)) < 0.15 * np.sqrt(np.mean(true_v**2))


def test_static_target_is_never_a_confident_model():
    rng = np.random.default_rng(7)
    p = FourierEKF()
    for t in np.arange(0.0, 6.0, 0.04):
        p.update(t, np.array([1.0, 2.0, 3.0]) + NOISE_MM * rng.standard_normal(3))
    pred = p.predict(6.1)
    assert not pred.valid
    assert np.linalg.norm(pred.position_mm - [1.0, 2.0, 3.0]) < 5 * NOISE_MM
