"""Per-beat servo errors and recovery after premature beats (issue 6, irregular rhythm).

A run with beat-to-beat variability and premature beats is judged beat by
beat. A *beat* is the interval between two consecutive true R-peaks,
``[r_k, r_{k+1})``; only beats lying wholly inside the evaluation window
count. Per beat: the maximum and the RMS of the 3-D tip error (true tip
against the true target plus the offset, as in
:func:`echoguide.pipeline.servo_metrics`).

Premature beats. ``premature[k]`` marks R-peak ``k`` as early (the
convention of :class:`echoguide.sim.cardiac.CardiacRhythm`): beat ``k - 1``
is the short *coupling* interval that the early R-peak ends, beat ``k`` is
the premature contraction with its compensatory pause.

Recovery, precisely:

* The *disturbed* beats of a premature R-peak ``k`` are beats ``k - 1``
  (its coupling interval: the motion there is already faster than a
  predictor that knows only past beats expects) through ``k + exclude_after``
  (default 2). Every other beat in the window is *regular*.
* The *envelope* is the ``percentile``-th (default 95th) percentile of the
  per-beat maximum error over the regular beats, plus ``slack_mm``
  (default 0): the error a regular beat of this run reaches 19 times in 20.
  It needs at least ``min_regular`` (default 5) regular beats, else it is
  undefined (NaN) and no recovery is judged.
* ``recovery_beats`` of a premature R-peak ``k`` is the smallest ``j >= 0``
  such that beat ``k + j`` has a maximum error within the envelope: 0 means
  the premature contraction itself stayed within it, 1 that only the
  premature beat (with its compensatory pause) was outside it, 2 that the
  beat after it was outside too, and so on. It is None when the window ends
  before such a beat (not observed to recover). "Recovers within two beats"
  is ``recovery_beats <= 2``. ``recovery_s`` is the same in time: from the
  premature R-peak to the start of that beat (0 when ``recovery_beats`` is 0).

The rule is relative to the run's own regular beats: a predictor whose
regular beats are good is held to that (a 0.3 mm excess after a premature
beat counts as not recovered), a poor one only to its own (poor) envelope;
the absolute bound (e.g. 3 mm) is a separate check on ``max_mm``. The
per-beat maxima of the coupling beat and of the beats ``k .. k + 3`` are
reported so that a reader can apply another rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BeatErrors", "beat_errors", "premature_recovery", "recovery_summary"]


@dataclass(frozen=True)
class BeatErrors:
    """Per-beat tip errors (mm) of one run; beat ``i`` runs from R-peak ``index[i]`` to the next."""

    index: np.ndarray  # (b,) int: the R-peak (into r_peaks_s) that starts each beat
    start_s: np.ndarray
    end_s: np.ndarray
    max_mm: np.ndarray
    rms_mm: np.ndarray
    r_peaks_s: np.ndarray = field(repr=False)

    def beat(self, k: int) -> int | None:
        """Position in these arrays of the beat starting at R-peak ``k``, None if not evaluated."""
        j = int(np.searchsorted(self.index, k))
        return j if j < self.index.size and self.index[j] == k else None


def _error_norm(run) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(run.t_s, dtype=float)
    e = np.asarray(run.tip_mm, dtype=float) - np.asarray(run.desired_tip_mm, dtype=float)
    return t, np.linalg.norm(e, axis=1) if e.ndim == 2 else np.abs(e)


def beat_errors(run, r_peaks_s, *, start_s: float, end_s: float | None = None) -> BeatErrors:
    """Maximum and RMS tip error of every beat wholly inside ``[start_s, end_s]``.

    Parameters
    ----------
    run : ServoRun or any object with ``t_s`` (n,), ``tip_mm`` and ``desired_tip_mm`` ((n, 3) or (n,))
    r_peaks_s : (m,) increasing true R-peak times (s)
    start_s, end_s : evaluation window (s); ``end_s`` default the last sample.
    """
    t, en = _error_norm(run)
    r = np.asarray(r_peaks_s, dtype=float)
    if r.ndim != 1 or (r.size > 1 and np.any(np.diff(r) <= 0)):
        raise ValueError("r_peaks_s must be a 1-D increasing array")
    end_s = float(t[-1]) if end_s is None else float(end_s)
    idx, s0, s1, mx, rms = [], [], [], [], []
    for k in range(r.size - 1):
        a, b = r[k], r[k + 1]
        if a < start_s or b > end_s + 1e-9:
            continue
        m = (t >= a) & (t < b)
        if not m.any():
            continue
        idx.append(k)
        s0.append(a)
        s1.append(b)
        mx.append(float(en[m].max()))
        rms.append(float(np.sqrt(np.mean(en[m] ** 2))))
    return BeatErrors(np.array(idx, dtype=int), np.array(s0), np.array(s1), np.array(mx), np.array(rms), r)


def premature_recovery(beats: BeatErrors, premature, *, exclude_after: int = 2, percentile: float = 95.0,
                       slack_mm: float = 0.0, min_regular: int = 5) -> dict:
    """Recovery of the per-beat maximum error after each premature R-peak (definition: module docstring).

    Parameters
    ----------
    beats : from :func:`beat_errors`
    premature : (m,) bool per R-peak of ``beats.r_peaks_s`` (True: R-peak came early)
    exclude_after, percentile, slack_mm, min_regular : see the module docstring.

    Returns
    -------
    dict with ``envelope_mm``, ``regular_beats``, ``premature_beats`` (premature R-peaks whose
    premature beat is evaluated), ``recovery_beats_max`` (worst case; None if there is none, or if
    one did not recover within the window) and ``events``: per premature R-peak its time,
    ``coupling_max_mm`` (beat k-1), ``beat_max_mm`` (beats k .. k+3, None where not evaluated),
    ``recovery_beats``.
    """
    prem = np.asarray(premature, dtype=bool)
    if prem.shape != beats.r_peaks_s.shape:
        raise ValueError(f"premature must have shape {beats.r_peaks_s.shape}, got {prem.shape}")
    pk = np.flatnonzero(prem)
    disturbed = np.zeros(beats.index.size, dtype=bool)
    for k in pk:
        disturbed |= (beats.index >= k - 1) & (beats.index <= k + exclude_after)
    regular = beats.max_mm[~disturbed]
    envelope = (float(np.percentile(regular, percentile)) + slack_mm) if regular.size >= min_regular else math.nan

    def mx(k):
        j = beats.beat(k)
        return None if j is None else round(float(beats.max_mm[j]), 4)

    events = []
    for k in pk:
        if beats.beat(int(k)) is None:
            continue  # the premature beat is outside the window
        rec = None
        if math.isfinite(envelope):
            j = 0
            while (b := beats.beat(int(k) + j)) is not None:
                if beats.max_mm[b] <= envelope:
                    rec = j
                    break
                j += 1
        rec_s = None
        if rec is not None and int(k) + rec < beats.r_peaks_s.size:
            rec_s = round(float(beats.r_peaks_s[int(k) + rec] - beats.r_peaks_s[k]), 4)
        events.append({"r_peak_s": round(float(beats.r_peaks_s[k]), 4), "r_peak_index": int(k),
                       "coupling_max_mm": mx(int(k) - 1),
                       "beat_max_mm": [mx(int(k) + j) for j in range(4)],
                       "recovery_beats": rec, "recovery_s": rec_s})
    recs = [e["recovery_beats"] for e in events]
    rec_s = [e["recovery_s"] for e in events]
    return {"envelope_mm": None if not math.isfinite(envelope) else round(envelope, 4),
            "envelope_rule": f"P{percentile:g} of regular beats' max + {slack_mm:g} mm",
            "regular_beats": int(regular.size), "beats": int(beats.index.size),
            "premature_beats": len(events),
            "recovery_beats_max": (max(recs) if recs and all(r is not None for r in recs) else None),
            "recovery_s_max": (max(rec_s) if rec_s and all(r is not None for r in rec_s) else None),
            "events": events}


def recovery_summary(run, r_peaks_s, premature, *, start_s: float, end_s: float | None = None,
                     **kwargs) -> dict:
    """:func:`beat_errors` then :func:`premature_recovery`, with the per-beat series and overall max/RMS.

    Adds ``max_mm`` / ``rms_mm`` over the whole window and ``per_beat``: ``r_peak_s``,
    ``max_mm``, ``rms_mm``, ``premature`` (the beat starts at a premature R-peak) lists.
    """
    beats = beat_errors(run, r_peaks_s, start_s=start_s, end_s=end_s)
    out = premature_recovery(beats, premature, **kwargs)
    t, en = _error_norm(run)
    end = float(t[-1]) if end_s is None else end_s
    m = (t >= start_s) & (t <= end + 1e-9)
    prem = np.asarray(premature, dtype=bool)
    out = {"max_mm": round(float(en[m].max()), 4), "rms_mm": round(float(np.sqrt(np.mean(en[m] ** 2))), 4), **out}
    out["per_beat"] = {"r_peak_s": [round(float(x), 4) for x in beats.start_s],
                       "max_mm": [round(float(x), 4) for x in beats.max_mm],
                       "rms_mm": [round(float(x), 4) for x in beats.rms_mm],
                       "premature": [bool(prem[k]) for k in beats.index]}
    return out
