"""A recorded RR-interval series as the simulated heart's rhythm (``experiment servo --rr-file``, issue 18).

The simulator's own rhythm law draws beat lengths from a model; a recorded
series (e.g. the sample NN-interval series shipped with ``pyhrv``) is a rhythm
nobody here generated. :func:`load_rr_ms` reads one (milliseconds, one per
line, or a 1-D ``.npy`` array) as untrusted input: the file's size and the
values are checked before use. :func:`rhythm_from_rr` lays the intervals out
as R-peaks, the first one interval before t = 0 (as
:meth:`echoguide.sim.cardiac.CardiacRhythm.generate` does). No beat is marked
premature: the series does not say, and the predictor must find out itself.
"""

from __future__ import annotations

import math
import os

import numpy as np

__all__ = ["MAX_RR_FILE_BYTES", "RR_RANGE_MS", "load_rr_ms", "rhythm_from_rr"]

MAX_RR_FILE_BYTES = 16 * 1024 * 1024
"""Largest RR file read (bytes): a day of beats in text is about 1 MB."""

RR_RANGE_MS = (200.0, 3000.0)
"""Plausible RR intervals (ms): 20 to 300 beats per minute."""


def load_rr_ms(path) -> np.ndarray:
    """RR intervals (ms, shape (n,), n >= 2) from a text file (one number per line, '#' comments) or ``.npy``.

    Raises ValueError with a one-line reason for a file that is too large, unreadable, not 1-D, or has
    values outside :data:`RR_RANGE_MS`.
    """
    p = os.fspath(path)
    size = os.path.getsize(p)
    if size > MAX_RR_FILE_BYTES:
        raise ValueError(f"{p}: {size} bytes, larger than the {MAX_RR_FILE_BYTES} accepted")
    if p.endswith(".npy"):
        try:
            rr = np.load(p, allow_pickle=False)
        except Exception as exc:  # a malformed file: say so in one line
            raise ValueError(f"{p}: not a readable .npy array ({exc})") from None
    else:
        vals = []
        with open(p, encoding="utf-8", errors="replace") as fh:
            for n, line in enumerate(fh, 1):
                s = line.split("#", 1)[0].strip()
                if not s:
                    continue
                try:
                    vals.append(float(s))
                except ValueError:
                    raise ValueError(f"{p}, line {n}: not a number: {s[:40]!r}") from None
        rr = np.array(vals)
    if rr.ndim != 1 or rr.size < 2 or not np.issubdtype(rr.dtype, np.number):
        raise ValueError(f"{p}: needs a 1-D series of at least 2 RR intervals, got shape {rr.shape}")
    rr = rr.astype(float)
    lo, hi = RR_RANGE_MS
    bad = ~np.isfinite(rr) | (rr < lo) | (rr > hi)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{p}: RR interval {i + 1} is {rr[i]:g} ms, outside {lo:g}-{hi:g} ms (milliseconds expected)")
    return rr


def rhythm_from_rr(rr_ms, duration_s: float, systole_law=None):
    """A :class:`~echoguide.sim.cardiac.CardiacRhythm` from the first intervals covering ``duration_s``.

    R-peak 0 is one interval before t = 0, R-peak 1 at t = 0; the series must cover
    ``duration_s`` plus one more interval (else ValueError). ``systole_law``: as for
    :class:`~echoguide.sim.cardiac.CardiacRhythm`.
    """
    from echoguide.sim.cardiac import CardiacRhythm

    rr = np.asarray(rr_ms, dtype=float) / 1000.0
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    peaks = np.concatenate([[-rr[0]], np.cumsum(rr[1:]) - rr[1]])
    n = int(np.searchsorted(peaks, duration_s, side="right")) + 1
    if n >= peaks.size:
        raise ValueError(f"the RR series covers {peaks[-1]:.1f} s, shorter than the {duration_s:g} s run")
    return CardiacRhythm(peaks[: n + 1], np.zeros(n + 1, dtype=bool), systole_law=systole_law)


def mean_bpm(rhythm, start_s: float, end_s: float) -> float:
    """The rhythm's mean rate (beats per minute) over R-peaks in ``[start_s, end_s]``."""
    r = np.asarray(rhythm.r_peaks_s, dtype=float)
    r = r[(r >= start_s) & (r <= end_s)]
    if r.size < 2:
        return float("nan")
    return 60.0 * (r.size - 1) / float(r[-1] - r[0])
