"""Per-beat errors and recovery after premature beats (issue 6): the measure on known input, then the servo."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from echoguide.experiments.rhythm import beat_errors, premature_recovery, recovery_summary


def _synthetic(r_peaks, burst, base_mm=0.5, dt=1e-3):
    """A run-like record: 0.5 mm error everywhere (with a small per-beat ripple), ``burst[k]`` mm peak in beat k."""
    r = np.asarray(r_peaks, dtype=float)
    t = np.arange(0.0, r[-1] + 0.5, dt)
    err = np.full(t.size, base_mm)
    for k in range(r.size - 1):
        m = (t >= r[k]) & (t < r[k + 1])
        err[m] += 0.01 * (k % 3)  # regular beats: 0.50, 0.51, 0.52 mm
        if k in burst:
            mid = np.flatnonzero(m)[m.sum() // 2]
            err[mid - 50: mid + 50] = burst[k]
    tip = np.zeros((t.size, 3))
    tip[:, 0] = err
    return SimpleNamespace(t_s=t, tip_mm=tip, desired_tip_mm=np.zeros((t.size, 3)))


R = np.concatenate((np.arange(0.0, 10.0, 1.0), [9.65, 11.0], np.arange(12.0, 20.0, 1.0)))  # premature at 9.65 s
PREM = np.zeros(R.size, dtype=bool)
PREM[10] = True  # R-peak 10 (9.65 s) came early: beat 9 is its coupling interval, beat 10 its premature beat


def test_beat_errors_per_beat_max_and_rms():
    run = _synthetic(R, {4: 2.0})
    b = beat_errors(run, R, start_s=2.0, end_s=15.0)
    # beats wholly inside the window: those starting at 2..13 s (beat 14 would end at 15 s: included at the edge)
    assert b.start_s[0] == 2.0 and b.end_s[-1] <= 15.0
    j = b.beat(4)
    assert b.max_mm[j] == pytest.approx(2.0)
    assert b.rms_mm[j] == pytest.approx(np.sqrt(0.9 * 0.51**2 + 0.1 * 4.0), rel=1e-2)
    assert b.max_mm[b.beat(3)] == pytest.approx(0.50)
    assert b.beat(1) is None  # starts before the window


@pytest.mark.parametrize("burst, expected", [
    ({}, 0),                              # no disturbance at all
    ({9: 2.0}, 0),                        # only the coupling beat disturbed: the premature beat is within
    ({10: 2.0}, 1),                       # error burst over exactly the premature beat
    ({10: 2.0, 11: 1.5}, 2),              # premature beat and the next one
    ({10: 2.0, 11: 1.5, 12: 0.9}, 3),     # three beats: "not within two"
])
def test_recovery_counts_beats_from_the_premature_contraction(burst, expected):
    run = _synthetic(R, burst)
    rec = premature_recovery(beat_errors(run, R, start_s=2.0), PREM)
    assert rec["premature_beats"] == 1
    assert rec["envelope_mm"] == pytest.approx(0.52, abs=1e-6)  # P95 of the regular beats (0.50-0.52 mm)
    assert rec["recovery_beats_max"] == expected
    ev = rec["events"][0]
    assert ev["r_peak_s"] == pytest.approx(9.65) and ev["recovery_beats"] == expected
    assert ev["coupling_max_mm"] == pytest.approx(burst.get(9, 0.50), abs=0.021)
    assert ev["beat_max_mm"][0] == pytest.approx(burst.get(10, 0.51), abs=0.021)


def test_regular_beats_exclude_the_disturbed_ones_and_unrecovered_is_none():
    # a large burst in the two beats after the premature one must not raise the envelope
    run = _synthetic(R, {10: 3.0, 11: 3.0, 12: 3.0})
    rec = premature_recovery(beat_errors(run, R, start_s=2.0), PREM)
    assert rec["regular_beats"] == rec["beats"] - 4  # beats 9, 10, 11, 12 are disturbed
    assert rec["envelope_mm"] == pytest.approx(0.52, abs=1e-6)
    assert rec["recovery_beats_max"] == 3
    # window ending before the error is back: not observed to recover
    rec = premature_recovery(beat_errors(run, R, start_s=2.0, end_s=13.0), PREM)
    assert rec["events"][0]["recovery_beats"] is None and rec["recovery_beats_max"] is None
    # a premature beat before the window is not counted, but its beats are still not "regular"
    rec = premature_recovery(beat_errors(run, R, start_s=10.5), PREM)
    assert rec["premature_beats"] == 0 and rec["recovery_beats_max"] is None


def test_recovery_summary_reports_window_figures_and_the_series():
    run = _synthetic(R, {10: 2.0})
    s = recovery_summary(run, R, PREM, start_s=2.0)
    assert s["max_mm"] == pytest.approx(2.0) and 0.5 < s["rms_mm"] < 0.7
    assert len(s["per_beat"]["max_mm"]) == s["beats"] and sum(s["per_beat"]["premature"]) == 1
    with pytest.raises(ValueError, match="shape"):
        premature_recovery(beat_errors(run, R, start_s=2.0), PREM[:-1])



@pytest.fixture(scope="module")
def irregular_run():
    """ekg-fourier in the closed loop, 60 bpm, 10 % RR variability, 5 % premature beats, seed 3.

    Seed 3's rhythm has its premature R-peak at 9.13 s, after five regular beats in the evaluation
    window (from 3 s), and two beats after it end before 12.8 s.
    """
    from echoguide.experiments.servo import run_servo_case

    case, _ = run_servo_case(60.0, predictor="ekg-fourier", seed=3, duration_s=12.8, variability=0.1,
                             premature_beat_rate=0.05)
    return case.metrics["rhythm"]


@pytest.mark.slow
def test_closed_loop_ekg_fourier_recovers_within_two_beats_of_a_premature_beat(irregular_run):
    # Measured: the premature beat (with its compensatory pause) stays within the regular beats'
    # envelope (recovery 0 beats; 1.19 mm max against an envelope of 1.37 mm)
    r = irregular_run
    assert r["premature_beats"] == 1 and r["regular_beats"] >= 5
    assert r["recovery_beats_max"] is not None and r["recovery_beats_max"] <= 2, r["events"]
    assert r["rms_mm"] < 1.0


@pytest.mark.slow
def test_closed_loop_ekg_fourier_error_never_exceeds_3_mm(irregular_run):
    # Measured: 2.40 mm, in the coupling beat before the premature R-peak (its diastole, cut short
    # by the early R-peak, runs faster than any causal predictor expects); systole follows the
    # preceding RR interval in the simulator and the predictor alike
    assert irregular_run["max_mm"] <= 3.0
