"""EKG-aided prediction around premature beats: detection and the compensatory-pause prior (issue 6).

Same protocol as test_predict.py: MitralMotion driven by a CardiacRhythm (~14 mm along PC1), 25 Hz
measurements with 0.15 mm noise delivered 60 ms late, R-peaks when they occur, predictions 90 ms ahead.
"""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.robot.predict import EKGAidedFourier
from echoguide.sim.cardiac import CardiacRhythm
from predict_support import simulate


def _premature_beat_errors(bpm, seed, duration_s=30.0, **kwargs):
    """Max prediction error (mm) in each premature beat (premature R-peak to the end of its pause)."""
    err, target_t, _, rhythm, p = simulate("ekg-fourier", bpm=bpm, premature=0.05, seed=seed, duration_s=duration_s,
                                           h_s=0.09, **kwargs)
    r = rhythm.r_peaks_s
    ks = [k for k in np.flatnonzero(rhythm.premature) if r[k - 1] > 5.0 and r[k + 1] < duration_s - 0.2]
    return [float(err[(target_t >= r[k]) & (target_t < r[k + 1])].max()) for k in ks], p


def test_premature_r_peaks_are_detected_and_start_a_compensatory_pause():
    p = EKGAidedFourier()
    for t in (0.0, 1.0, 2.0, 3.0, 4.0, 5.0):
        p.observe_r_peak(t)
    assert p.n_premature == 0
    p.observe_r_peak(5.65)  # 65 % of the sinus interval: premature
    assert p.n_premature == 1
    rr, sd = p._prior(p._n_peaks - 1)
    assert rr == pytest.approx(1.35) and sd == pytest.approx(0.135)  # full compensatory pause: 0.65 + 1.35 = 2 RR
    p.observe_r_peak(7.0)  # the pause ends: a sinus beat follows
    assert p.n_premature == 1 and p._prior(p._n_peaks - 1)[0] == pytest.approx(1.0)
    # a sinus beat 15 % short is not premature; without the option the prior is the sinus median
    q = EKGAidedFourier(compensatory_pause=False)
    for t in (0.0, 1.0, 2.0, 3.0, 4.0, 4.85, 5.5):
        q.observe_r_peak(t)
    assert q.n_premature == 1 and q._prior(q._n_peaks - 1)[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="premature_fraction"):
        EKGAidedFourier(premature_fraction=1.0)
    with pytest.raises(TypeError, match="compensatory_pause"):
        EKGAidedFourier(compensatory_pause=1)


def test_compensatory_pause_prior_halves_the_error_of_the_premature_beat():
    # The simulator's premature beat lasts 2 RR - coupling (a full compensatory pause); its systole
    # is set by the coupling interval (known at its R-peak), its diastole fills the pause: predicted
    # as a sinus beat, its E wave comes ~80 ms early. Measured (60 bpm, seed 3, 30 s; two premature
    # beats): max 3.3 / 3.4 mm without the prior, 0.66 / 0.88 mm with it.
    with_prior, p = _premature_beat_errors(60.0, seed=3)
    without, _ = _premature_beat_errors(60.0, seed=3, compensatory_pause=False)
    assert len(with_prior) == 2 and p.n_premature == 2
    for a, b in zip(with_prior, without):
        assert a < 0.5 * b, (with_prior, without)
        assert a < 3.0, with_prior


def test_warp_follows_the_preceding_interval_like_the_simulator():
    # Systole is set by the RR before the beat (known at its R-peak), in the simulator and the
    # predictor alike: given the beat's true length, the predictor's warp is the simulator's phase,
    # also in the beats around premature R-peaks.
    from echoguide.robot.predict import _HOLD_EPS, _warp

    rhythm = CardiacRhythm.generate(20.0, bpm=75.0, variability=0.1, premature_beat_rate=0.2, seed=4)
    peaks = rhythm.r_peaks_between(0.0, 20.0)
    premature = rhythm.premature[np.searchsorted(rhythm.r_peaks_s, peaks)]
    p = EKGAidedFourier()
    for r in peaks:
        p.observe_r_peak(r)
    first = p._n_peaks - len(p._peaks)  # the R-peaks it still holds
    assert premature[first + 1 : p._n_peaks - 1].sum() >= 2
    for k in range(first + 1, p._n_peaks - 1):
        r0, rr = peaks[k], peaks[k + 1] - peaks[k]
        assert p._shape(k)[0] == pytest.approx(r0 - peaks[k - 1])  # the RR before the beat
        tau = np.linspace(0.0, rr, 400, endpoint=False)
        truth = rhythm.phase(r0 + tau)
        model = np.array([_warp(x, rr, (0.35, 0.5), *p._shape(k))[0] for x in tau])
        keep = truth < 1.0 - _HOLD_EPS
        np.testing.assert_allclose(model[keep], truth[keep], atol=1e-9)
