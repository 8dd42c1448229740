"""Worker threads of the real-time loops: named threads that stop together, and the tracking workers.

:class:`ThreadedLoop` is the base of :class:`~echoguide.runtime.servo_loop.RealtimeServo`
and :class:`~echoguide.runtime.tracking_loop.RealtimeTracking`: it starts
named daemon threads (each guarded: the first to fail stops the rest and is
reported by :attr:`ThreadedLoop.failed`), and builds the workers that run
both trackers on the newest volume, in threads or in a
:class:`~echoguide.runtime.tracker_process.TrackerProcess`, fed through
:class:`~echoguide.runtime.slots.LatestSlot` mailboxes.
"""

from __future__ import annotations

import collections
import gc
import logging
import os
import threading
import time

import numpy as np

from echoguide.runtime import scheduling
from echoguide.runtime.slots import LatestSlot

logger = logging.getLogger(__name__)

__all__ = ["ThreadedLoop", "default_parallel", "percentiles", "usable_cpus", "found_fractions"]


class ThreadedLoop:
    """Named worker threads that stop together: the first one to fail stops the rest (``failed``)."""

    def _init_threads(self, tracker_process: bool = False, tracking_priority: int = 0) -> None:
        self.tracker_process = bool(tracker_process)
        self.tracking_priority = tracking_priority  # validated by the caller (RealtimeServo)
        self.tracking_real_time = False  # whether the tracker processes and their feeding thread got SCHED_FIFO
        self._process = None  # the TrackerProcess, while started
        self._compute_ms = {"instrument": collections.deque(maxlen=10_000), "target": collections.deque(maxlen=10_000)}
        self._compute_lock = threading.Lock()  # a deque cannot be copied while another thread appends
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._errors: list[BaseException] = []

    def _freeze_heap(self) -> None:
        """Move every object alive now to the collector's permanent generation (see :meth:`_start_threads`)."""
        # Every object alive now (numba, numpy, the scene: hundreds of thousands) moves to the
        # collector's permanent generation: a full collection otherwise scans them all, holding the
        # GIL for ~85 ms, and the stalled 1 kHz loop lets the robot run open loop (9-24 mm tip
        # excursions measured on 2 cores). The collector still runs, on what the loop allocates.
        gc.collect()
        gc.freeze()

    def _start_threads(self, workers, *, freeze: bool = True) -> None:
        """Start the named worker threads; first (``freeze``) freeze the heap, which takes a while."""
        if freeze:
            self._freeze_heap()
        for name, fn in workers:
            th = threading.Thread(target=self._guard(fn), name=f"echoguide-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def _join_threads(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for th in self._threads:
            th.join(max(0.0, deadline - time.monotonic()))
        self._threads = []
        gc.unfreeze()

    def _tracking_workers(self, parallel: bool, instrument_step, target_step) -> tuple[dict, tuple]:
        """The mailboxes (name -> LatestSlot) and thread bodies running both trackers on the newest volume.

        With ``self.tracker_process`` the trackers run in a
        :class:`~echoguide.runtime.tracker_process.TrackerProcess` (:meth:`_process_step`): one
        thread hands it each newest volume and waits, without the GIL, for its answers.

        ``parallel``: one thread per tracker, each with its own mailbox.
        Otherwise one thread runs the instrument tracker, then the target
        tracker on the same volume (its ``exclude`` is that volume's
        instrument pose). On two cores the sequential order is faster for
        both: parallel trackers fight each other (and the simulator) for the
        cores and for the GIL their Python parts need, and each took ~2x as long.
        ``instrument_step(item)`` returns the instrument pose;
        ``target_step(item, instrument_pose)``.
        """
        def drain(slot, step):
            def run():
                if self._process is not None and self.tracking_priority > 0:
                    self.tracking_real_time = self._process.real_time and scheduling.real_time(
                        self.tracking_priority)
                while not self._stop.is_set():
                    item = slot.get(0.2)
                    if item is not None:
                        step(item)
            return run

        if self.tracker_process:
            slots = {"trackers": LatestSlot()}
            return slots, (("track", drain(slots["trackers"], self._process_step)),)
        if parallel:
            slots = {"instrument": LatestSlot(), "target": LatestSlot()}
            return slots, (("track-instrument", drain(slots["instrument"], instrument_step)),
                           ("track-target", drain(slots["target"], lambda item: target_step(item, None))))
        slots = {"trackers": LatestSlot()}
        return slots, (("track", drain(slots["trackers"], lambda item: target_step(item, instrument_step(item)))),)

    def _start_tracker_process(self, warm_up) -> None:
        """With ``tracker_process``: start the tracker process(es), which track ``warm_up`` once first."""
        if self.tracker_process:
            from echoguide.runtime.tracker_process import TrackerProcess

            self._process = TrackerProcess(self.instrument_tracker, self.target_tracker,
                                           parallel=self.parallel_trackers, warm_up=warm_up,
                                           priority=self.tracking_priority).start()

    def _close_tracker_process(self) -> None:
        if self._process is not None:
            self._process.close()
            self._process = None

    def _process_step(self, item) -> None:
        """Track one volume in the tracker process(es); use each pose as it arrives."""
        for kind, pose in self._process.track(item[0], exclude=self._instrument):
            if kind == "instrument":
                self._use_instrument(item, pose)
            else:
                self._use_target(item, pose)
            with self._compute_lock:
                self._compute_ms[kind].append(1e3 * self._process.last_compute_s[kind][0])

    def _compute_percentiles(self) -> dict | None:
        """Per tracker, median and p99 (ms) of its compute time in the tracker process (None with threads)."""
        if not self.tracker_process:
            return None
        with self._compute_lock:
            held = {k: list(v) for k, v in self._compute_ms.items()}
        return {k: percentiles(v) for k, v in held.items()}

    @property
    def failed(self) -> BaseException | None:
        """The exception that ended a worker thread, if one did."""
        return self._errors[0] if self._errors else None

    def _guard(self, fn):
        def run():
            try:
                fn()
            except BaseException as exc:  # a dead worker must stop the loop (and the robot), not vanish
                logger.exception("pipeline thread failed")
                self._errors.append(exc)
                self._stop.set()
        return run

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def default_parallel(parallel_trackers: bool | None, tracker_process: bool, cpus: int) -> bool:
    """One worker per tracker? Processes: yes (no shared GIL); threads: only with 4 or more CPUs."""
    if parallel_trackers is not None:
        return bool(parallel_trackers)
    return bool(tracker_process) or cpus >= 4


def percentiles(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=float)
    if not v.size:
        return {"median": None, "p99": None}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def found_fractions(results) -> dict:
    """Per tracker, the fraction of its results that found the object (None before any)."""
    out = {}
    for name in ("instrument", "target"):
        found = [r[4] for r in results if r[0] == name]
        out[name] = float(np.mean(found)) if found else None
    return out
