"""The simulated EKG: a rhythm's R-peaks, reported as the host clock passes them.

:class:`SimulatedEkg` implements :class:`echoguide.devices.EkgSource` for
the real-time loop, from R-peak times in simulated time (a
:class:`~echoguide.sim.CardiacRhythm`'s ``r_peaks_s``, or a servo rig's),
with simulated time 0 at the loop's clock zero (:meth:`SimulatedEkg.start`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from echoguide.devices.ekg import EkgSource

__all__ = ["SimulatedEkg"]


class SimulatedEkg(EkgSource):
    """R-peaks at given simulated times, each reported ``delay_s`` after it occurred.

    Parameters
    ----------
    r_peaks_s : (n,) array_like
        R-peak times (s, simulated time), increasing.
    delay_s : float
        Detection delay: a peak at t is reported once the host clock passes
        ``t + delay_s`` (default 0: at once).
    """

    def __init__(self, r_peaks_s, *, delay_s: float = 0.0) -> None:
        peaks = np.asarray(r_peaks_s, dtype=float).reshape(-1)
        if peaks.size and (not np.all(np.isfinite(peaks)) or np.any(np.diff(peaks) <= 0)):
            raise ValueError("r_peaks_s must be finite and increasing")
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        self.r_peaks_s = peaks
        self.delay_s = float(delay_s)
        self._peaks = peaks.tolist()  # Python floats: polled at 1 kHz
        self._next = 0
        self._epoch_s: float | None = None

    def start(self, epoch_s: float) -> None:
        """Simulated time 0 is host-clock ``epoch_s``; peaks before it are never reported."""
        self._epoch_s = float(epoch_s)
        self._next = int(np.searchsorted(self.r_peaks_s, 0.0))

    def poll(self) -> Sequence[float]:
        if self._epoch_s is None:
            raise RuntimeError("SimulatedEkg.start(epoch_s) was not called")
        due = time.perf_counter() - self._epoch_s - self.delay_s
        i, peaks = self._next, self._peaks
        if i >= len(peaks) or peaks[i] > due:
            return ()
        j = i
        while j < len(peaks) and peaks[j] <= due:
            j += 1
        self._next = j
        return tuple(self._epoch_s + p for p in peaks[i:j])
