"""A beat's systole follows the preceding RR interval (restitution), not the beat's own length.

echoguide.sim.cardiac: beat k's systole is systole_duration_s(RR_{k-1}) (beat 0: its own RR),
at most 0.8 RR_k; phase 0.35 falls exactly at its end.
"""

import numpy as np
import pytest

from echoguide.sim.cardiac import (
    SYSTOLE_MAX_FRACTION,
    SYSTOLE_PHASE,
    CardiacRhythm,
    systole_duration_s,
)


def test_coupling_beat_before_a_premature_r_peak_has_the_systole_of_its_predecessor():
    # sinus 1 s, premature R-peak at 2.65 s (coupling 0.65 s), full compensatory pause to 4 s
    r = CardiacRhythm([0.0, 1.0, 2.0, 2.65, 4.0, 5.0], premature=[False, False, False, True, False, False])
    coupling, premature, after_pause = 2, 3, 4
    # the coupling beat's systole is a normal sinus one (0.35 s), not sqrt(0.65) * 0.35 s = 0.28 s:
    # the early R-peak interrupts its diastole, it has not happened when the systole runs
    assert r.systole_durations_s[coupling] == pytest.approx(0.35)
    assert r.systole_end_s(coupling) == pytest.approx(2.35)
    assert r.phase(2.35) == pytest.approx(SYSTOLE_PHASE, abs=1e-12)
    assert r.phase(2.30) < SYSTOLE_PHASE  # the old rule (own RR) would have ended systole at 2.282 s
    # the premature beat has the short systole of its coupling interval, the next one that of the pause
    assert r.systole_durations_s[premature] == pytest.approx(systole_duration_s(0.65))
    assert r.systole_durations_s[after_pause] == pytest.approx(systole_duration_s(1.35))
    # beat 0 has no predecessor: its own RR
    assert r.systole_durations_s[0] == pytest.approx(systole_duration_s(1.0))


def test_generated_premature_beats_follow_the_preceding_interval():
    r = CardiacRhythm.generate(60.0, bpm=75.0, variability=0.1, premature_beat_rate=0.1, seed=4)
    rr = r.rr_intervals_s
    m = np.flatnonzero(r.premature)
    m = m[m >= 2]
    assert m.size >= 3
    # coupling beats (m - 1): the interval before them sets the systole, at most 0.8 of the beat
    # (one here is clamped: a 0.47 s coupling interval right after a 1.16 s compensatory pause)
    expected = np.minimum(systole_duration_s(rr[m - 2]), SYSTOLE_MAX_FRACTION * rr[m - 1])
    assert np.sum(expected == systole_duration_s(rr[m - 2])) >= 3
    np.testing.assert_allclose(r.systole_durations_s[m - 1], expected, rtol=1e-12)
    np.testing.assert_allclose(r.systole_end_s(m - 1), r.r_peaks_s[m - 1] + expected, rtol=1e-12)
    np.testing.assert_allclose(r.phase(r.systole_end_s(m - 1)), SYSTOLE_PHASE, atol=1e-9)
    # and not by the coupling interval's own length (the previous rule)
    assert np.all(np.abs(r.systole_durations_s[m - 1] - systole_duration_s(rr[m - 1])) > 0.03)
    # premature beats (m): the short systole of their coupling interval
    np.testing.assert_allclose(r.systole_durations_s[m], systole_duration_s(rr[m - 1]), rtol=1e-12)


def test_end_of_systole_does_not_depend_on_the_next_r_peak():
    a = CardiacRhythm([0.0, 1.0, 2.0, 3.0, 4.0])
    b = CardiacRhythm([0.0, 1.0, 2.0, 2.6, 4.0])  # beat 2 cut short by an early R-peak
    np.testing.assert_allclose(a.systole_end_s([0, 1, 2]), b.systole_end_s([0, 1, 2]), atol=1e-15)


def test_short_beat_after_a_long_one_keeps_a_diastole_and_a_smooth_warp():
    # systole_duration_s(1.5) = 0.43 s would not fit the 0.3 s beat after it: clamped to 0.8 RR
    r = CardiacRhythm([0.0, 1.5, 1.8, 2.8])
    assert r.systole_durations_s[1] == pytest.approx(SYSTOLE_MAX_FRACTION * 0.3)
    assert r.phase(1.5 + 0.24) == pytest.approx(SYSTOLE_PHASE, abs=1e-12)
    assert r.systole_durations_s[2] == pytest.approx(systole_duration_s(0.3))
    t = np.linspace(r.start_s + 1e-3, r.end_s - 1e-3, 20_001)
    assert np.all(np.diff(r.unwrapped_phase(t)) > 0)
    assert r.phase_rate_per_s(t).min() > 0
    knots = np.concatenate((r.r_peaks_s[1:-1], r.systole_end_s(np.arange(r.n_beats))))
    np.testing.assert_allclose(r.phase_rate_per_s(knots - 1e-9), r.phase_rate_per_s(knots + 1e-9), rtol=1e-5)


def test_steady_rhythm_is_unchanged_and_generation_deterministic():
    r = CardiacRhythm.generate(10.0, bpm=90.0)
    np.testing.assert_allclose(r.systole_durations_s, systole_duration_s(60.0 / 90.0), rtol=1e-12)
    kw = {"bpm": 70.0, "variability": 0.1, "premature_beat_rate": 0.05, "seed": 7}
    a, b = CardiacRhythm.generate(20.0, **kw), CardiacRhythm.generate(20.0, **kw)
    np.testing.assert_array_equal(a.systole_durations_s, b.systole_durations_s)
    t = np.linspace(a.start_s, a.end_s, 5_001)[:-1]
    np.testing.assert_array_equal(a.phase(t), b.phase(t))


def test_another_systole_law_sets_every_beat_systole():
    from echoguide.sim.cardiac import CardiacRhythm

    r = np.array([0.0, 1.0, 1.5, 2.5, 3.3])
    fixed = CardiacRhythm(r, systole_law=(0.30, 0.0))
    np.testing.assert_allclose(fixed.systole_durations_s, 0.30)  # every beat, whatever its RR
    qt = CardiacRhythm(r, systole_law=(0.28, 0.5))
    prev = np.array([1.0, 1.0, 0.5, 1.0])  # the RR before each beat (beat 0: its own)
    np.testing.assert_allclose(qt.systole_durations_s, 0.28 * np.sqrt(prev))
    np.testing.assert_allclose(CardiacRhythm(r).systole_durations_s, 0.35 * np.sqrt(prev))
    with pytest.raises(ValueError, match="systole_law"):
        CardiacRhythm(r, systole_law=(0.9, 0.5))
