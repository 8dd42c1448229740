"""An EKG over Lab Streaming Layer: raw samples in, R-peak times out (an :class:`~echoguide.devices.EkgSource`).

Lab Streaming Layer (LSL, ``pylsl``) is the research standard for streaming
physiological signals: EKG amplifiers (BITalino, g.tec, Biosemi...) and
patient-monitor bridges publish an outlet, any program on the network opens
an inlet by the stream's name and gets time-stamped samples. LSL stamps
each sample on the sender's ``local_clock()`` and maps it onto the
receiver's (``proc_clocksync``); on Linux that clock is ``CLOCK_MONOTONIC``,
the host clock of :mod:`echoguide.devices`, and the offset between the two
is measured at start all the same.

R-peaks are found by :class:`RPeakDetector`, NeuroKit2's default QRS
detector (``neurokit2.ecg_clean`` then ``neurokit2.ecg_peaks``,
``method="neurokit"``: a band-pass, then the QRS complexes' steep slopes,
Makowski et al. 2021, Behav. Res. Methods 53:1689), run on a sliding
window. Why NeuroKit2: MIT-licensed (echoguide is BSD), maintained, validated
on public EKG databases, and plain numpy/scipy; the Pan-Tompkins family of
``py-ecg-detectors`` is GPL-3.0, and HeartPy targets the photoplethysmogram.

Needs the optional packages ``pylsl`` and ``neurokit2`` (``pip install
'echoguide[ekg]'``); importing this module does not import them.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Sequence

import numpy as np

from echoguide.devices.ekg import EkgSource

logger = logging.getLogger(__name__)

__all__ = ["RPeakDetector", "LslEkgSource", "EkgReplay", "parse_lsl_spec"]


def parse_lsl_spec(spec: str) -> str:
    """``lsl://NAME`` -> the LSL stream name."""
    if not isinstance(spec, str) or not spec.startswith("lsl://") or not spec[6:].strip() or "?" in spec:
        raise ValueError(f"EKG must be lsl://STREAM_NAME, got {spec!r}")
    return spec[6:]


class RPeakDetector:
    """R-peaks in a sampled EKG, found as samples arrive, by NeuroKit2's detector on a sliding window.

    Parameters
    ----------
    sampling_rate_hz : float
        The EKG's sampling rate (Hz, at least 100).
    window_s : float
        Length of the window the detector runs on (s).
    every_s : float
        How often it runs (s of signal).
    settle_s : float
        A peak is reported once this much signal follows it (the band-pass
        and the detector need it: nearer the window's end a peak may still
        move or vanish). The detection delay is ``settle_s`` to
        ``settle_s + every_s`` plus the transport.
    refractory_s : float
        Peaks closer than this to the last one reported are the same beat.
    """

    def __init__(self, sampling_rate_hz: float, *, window_s: float = 6.0, every_s: float = 0.1,
                 settle_s: float = 0.35, refractory_s: float = 0.25) -> None:
        if not (math.isfinite(sampling_rate_hz) and sampling_rate_hz >= 100):
            raise ValueError(f"sampling_rate_hz must be >= 100, got {sampling_rate_hz}")
        if not (window_s >= 2.0 and 0 < every_s < window_s and 0 < settle_s < window_s / 2 and refractory_s > 0):
            raise ValueError("need window_s >= 2, 0 < every_s < window_s, 0 < settle_s < window_s / 2, refractory_s > 0")
        import neurokit2  # noqa: F401  (fail here, not on the first window)

        self.fs = float(sampling_rate_hz)
        self.window_s, self.every_s, self.settle_s, self.refractory_s = window_s, every_s, settle_s, refractory_s
        n = int(round(window_s * self.fs))
        self._t: collections.deque = collections.deque(maxlen=n)
        self._x: collections.deque = collections.deque(maxlen=n)
        self._last_run_t = -math.inf
        self._last_peak_t = -math.inf

    def update(self, t_s, samples) -> list[float]:
        """Add samples (times ``t_s`` (n,), values (n,)); returns the R-peak times newly settled."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        x = np.asarray(samples, dtype=float).reshape(-1)
        if t.shape != x.shape:
            raise ValueError("t_s and samples must have the same length")
        ok = np.isfinite(t) & np.isfinite(x)
        self._t.extend(t[ok].tolist())
        self._x.extend(x[ok].tolist())
        if not self._t or self._t[-1] - self._last_run_t < self.every_s:
            return []
        if self._t[-1] - self._t[0] < min(2.0, self.window_s - self.every_s):
            return []
        import neurokit2 as nk

        self._last_run_t = self._t[-1]
        tt = np.asarray(self._t)
        xx = np.asarray(self._x)
        try:
            clean = nk.ecg_clean(xx, sampling_rate=int(round(self.fs)), method="neurokit")
            _, info = nk.ecg_peaks(clean, sampling_rate=int(round(self.fs)), method="neurokit")
        except Exception as exc:  # a flat or broken window: no peaks, never a dead loop
            logger.debug("R-peak detection failed on a window: %s", exc)
            return []
        idx = np.asarray(info.get("ECG_R_Peaks", []), dtype=int)
        out = []
        for ti in tt[idx[(idx >= 0) & (idx < tt.size)]]:
            if ti > tt[-1] - self.settle_s:
                break
            if ti - self._last_peak_t >= self.refractory_s:
                out.append(float(ti))
                self._last_peak_t = float(ti)
        return out


class LslEkgSource(EkgSource):
    """R-peaks of an EKG streamed over LSL: an inlet thread feeds :class:`RPeakDetector`.

    Parameters
    ----------
    name : str
        The LSL stream's name (``echoguide demo --ekg lsl://NAME``).
    channel : int
        Which channel of the stream is the EKG lead.
    resolve_timeout_s : float
        How long to look for the stream on the network.
    detector : RPeakDetector, optional
        Default: one for the stream's nominal rate.

    Raises
    ------
    ConnectionError
        No stream of that name within ``resolve_timeout_s``.
    ValueError
        The stream has no regular sampling rate, or not that channel.
    """

    def __init__(self, name: str, *, channel: int = 0, resolve_timeout_s: float = 5.0,
                 detector: RPeakDetector | None = None) -> None:
        import pylsl

        streams = pylsl.resolve_byprop("name", name, minimum=1, timeout=float(resolve_timeout_s))
        if not streams:
            raise ConnectionError(f"no LSL stream named {name!r} found within {resolve_timeout_s:g} s")
        info = streams[0]
        fs = float(info.nominal_srate())
        if not fs > 0:
            raise ValueError(f"LSL stream {name!r} has no regular sampling rate")
        if not 0 <= int(channel) < info.channel_count():
            raise ValueError(f"LSL stream {name!r} has {info.channel_count()} channel(s), no channel {channel}")
        self.name = name
        self.channel = int(channel)
        self.sampling_rate_hz = fs
        self.detector = detector if detector is not None else RPeakDetector(fs)
        self._inlet = pylsl.StreamInlet(info, max_buflen=30, processing_flags=pylsl.proc_clocksync)
        # LSL's clock -> the host clock (both CLOCK_MONOTONIC on Linux: the offset is ~0, measured anyway)
        self._offset_s = time.perf_counter() - pylsl.local_clock()
        self._peaks: collections.deque = collections.deque()
        self._stop = threading.Event()
        self.samples_received = 0
        self._thread = threading.Thread(target=self._pull, name="echoguide-ekg", daemon=True)
        self._thread.start()

    def _pull(self) -> None:
        while not self._stop.is_set():
            try:
                chunk, stamps = self._inlet.pull_chunk(timeout=0.1, max_samples=4096)
            except Exception as exc:  # a lost stream: keep trying (LSL recovers), never kill the loop
                logger.warning("LSL stream %r: %s", self.name, exc)
                self._stop.wait(0.5)
                continue
            if not stamps:
                continue
            x = np.asarray(chunk, dtype=float).reshape(len(stamps), -1)[:, self.channel]
            t = np.asarray(stamps, dtype=float) + self._offset_s
            self.samples_received += len(stamps)
            for p in self.detector.update(t, x):
                self._peaks.append(p)

    def poll(self) -> Sequence[float]:
        out = []
        while self._peaks:
            out.append(self._peaks.popleft())
        return out

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        try:
            self._inlet.close_stream()
        except Exception:  # already closed
            pass


class EkgReplay:
    """Replay a recorded EKG over LSL at its own rate, as an amplifier would stream it.

    ``samples`` (n,) at ``sampling_rate_hz``; :meth:`run` pushes chunks of
    ``chunk_s`` stamped with the LSL clock as they are due (``loop``: start
    over at the end) until :meth:`stop`. ``first_sample_s``: the LSL time of
    sample 0, once running.
    """

    def __init__(self, samples, sampling_rate_hz: float, *, name: str = "echoguide-ekg", chunk_s: float = 0.02,
                 loop: bool = False) -> None:
        import pylsl

        self.samples = np.asarray(samples, dtype=np.float32).reshape(-1)
        self.fs = float(sampling_rate_hz)
        self.name = name
        self.chunk = max(1, int(round(chunk_s * self.fs)))
        self.loop = bool(loop)
        info = pylsl.StreamInfo(name, "ECG", 1, self.fs, "float32", f"echoguide-replay-{name}")
        self._outlet = pylsl.StreamOutlet(info, chunk_size=self.chunk)
        self._stop = threading.Event()
        self.first_sample_s: float | None = None

    def run(self) -> None:
        import pylsl

        t0 = pylsl.local_clock()
        self.first_sample_s = t0
        n, i = self.samples.size, 0
        while not self._stop.is_set():
            j = min(n, i + self.chunk)
            due = t0 + (j - 1) / self.fs
            wait = due - pylsl.local_clock()
            if wait > 0 and self._stop.wait(wait):
                break
            self._outlet.push_chunk(self.samples[i:j].reshape(-1, 1).tolist(), due)
            i = j
            if i >= n:
                if not self.loop:
                    break
                t0, i = t0 + n / self.fs, 0

    def stop(self) -> None:
        self._stop.set()
