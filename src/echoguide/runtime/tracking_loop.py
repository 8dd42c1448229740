"""Both trackers in real time on volumes from any source, with no robot in the loop.

For ``echoguide demo --source igtl://HOST:PORT`` (an OpenIGTLink sender: a
scanner, PLUS, a recording replayed) and for recordings played back: the
loop is open, the trackers' poses go to the viewer.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from echoguide.runtime.workers import ThreadedLoop, default_parallel, found_fractions, percentiles, usable_cpus

logger = logging.getLogger(__name__)

__all__ = ["RealtimeTracking"]


class RealtimeTracking(ThreadedLoop):
    """Both trackers, in real time, on volumes from an outside source (no robot in the loop).

    For ``echoguide demo --source igtl://HOST:PORT``: volumes come from an
    OpenIGTLink sender (a scanner, PLUS, a recording replayed by pyigtl);
    the robot of :class:`~echoguide.runtime.servo_loop.RealtimeServo` is not in those images, so the loop
    is open: the instrument and target trackers run in their own threads on
    the newest volume (older ones are skipped and counted) and their poses
    go to ``on_state`` in the viewer's schema.

    Parameters
    ----------
    source : VolumeSource
        Any :class:`~echoguide.devices.VolumeSource` (an OpenIGTLink stream,
        a recording); a frame's ``received_s`` (host clock) is its arrival,
        or the instant the loop takes it where the source does not say.
    instrument_tracker, target_tracker : the trackers (``update(volume)``;
        the target's with ``exclude=`` the newest instrument pose).
    on_volume, on_state : callbacks as for :class:`~echoguide.runtime.servo_loop.RealtimeServo`.

    Latencies are measured from a volume's arrival: the sender's clock is
    not ours, so the scanner's own delay is not included.
    ``parallel_trackers`` and ``tracker_process`` as for :class:`~echoguide.runtime.servo_loop.RealtimeServo`;
    ``warm_up``: a volume the tracker process tracks once before :meth:`start`
    returns (its kernels load then, not on the first streamed volume).
    """

    def __init__(self, source, *, instrument_tracker, target_tracker, on_volume: Callable | None = None,
                 on_state: Callable | None = None, max_results: int = 200_000,
                 parallel_trackers: bool | None = None, tracker_process: bool = False,
                 warm_up=None) -> None:
        self.parallel_trackers = default_parallel(parallel_trackers, tracker_process, usable_cpus())
        self.source = source
        self.instrument_tracker = instrument_tracker
        self.target_tracker = target_tracker
        self.on_volume = on_volume
        self.on_state = on_state
        self._init_threads(tracker_process)
        self._warm_up = warm_up
        self._volumes, self._trackers = self._tracking_workers(self.parallel_trackers, self._instrument_step,
                                                               self._target_step)
        self._instrument = None
        self._target = None
        self._lock = threading.Lock()
        self._results: collections.deque = collections.deque(maxlen=max_results)
        self.frames = 0
        self.frames_untrackable = 0  # received volumes the trackers cannot search (2-D, tiny, bad grey scale)
        self._perf0 = time.perf_counter()
        self._unix0 = time.time()

    def start(self) -> "RealtimeTracking":
        """Start the threads (first the tracker process, with ``tracker_process``; ``warm_up``: a volume
        it tracks once before the clock starts)."""
        self._start_tracker_process(self._warm_up)
        self._perf0, self._unix0 = time.perf_counter(), time.time()
        self.source.start(self._perf0)
        self._start_threads((("receive", self._receive), *self._trackers))
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self.source.close()
        for slot in self._volumes.values():
            slot.close()
        self._join_threads(timeout_s)
        self._close_tracker_process()

    def _receive(self) -> None:
        from echoguide.track.radon import tracking_problem

        for frame in self.source:
            if self._stop.is_set():
                break
            received = time.perf_counter() if frame.received_s is None else float(frame.received_s)
            problem = tracking_problem(frame.volume)
            if problem is not None:  # e.g. a 2-D B-mode image from PLUS: counted and skipped, never fatal
                self.frames_untrackable += 1
                (logger.warning if self.frames_untrackable == 1 else logger.debug)(
                    "volume %d not tracked: %s", int(frame.volume.frame_index), problem)
                continue
            t = received - self._perf0
            for slot in self._volumes.values():
                slot.put((frame.volume, t))
            self.frames += 1
            if self.on_volume is not None:
                self.on_volume(frame.volume, frame.truth, self._unix0 + t)

    def _publish(self, volume, t_s: float) -> None:
        """Both trackers' newest poses (see :meth:`~echoguide.runtime.servo_loop.RealtimeServo._publish_state`)."""
        if self.on_state is None:
            return
        state = {"t_s": float(t_s), "acquired_unix_s": self._unix0 + float(t_s),
                 "frame_index": int(volume.frame_index), "source": "openigtlink"}
        inst, target = self._instrument, self._target
        if inst is not None:
            state["instrument"] = {"tip_mm": inst.tip_mm.tolist() if inst.found else None,
                                   "direction": inst.direction.tolist() if inst.found else None,
                                   "status": inst.status}
        if target is not None:
            state["target"] = {"position_mm": target.position_mm.tolist() if target.found else None,
                               "normal": target.normal.tolist() if target.found else None, "status": target.status}
        self.on_state(state)

    def _instrument_step(self, item):
        return self._use_instrument(item, self.instrument_tracker.update(item[0]))

    def _use_instrument(self, item, pose):
        volume, t = item
        self._instrument = pose
        with self._lock:
            self._results.append(("instrument", t, t, time.perf_counter() - self._perf0, pose.found))
        self._publish(volume, t)
        return pose

    def _target_step(self, item, instrument_pose) -> None:
        exclude = instrument_pose if instrument_pose is not None else self._instrument
        self._use_target(item, self.target_tracker.update(item[0], exclude=exclude))

    def _use_target(self, item, pose) -> None:
        volume, t = item
        self._target = pose
        with self._lock:
            self._results.append(("target", t, t, time.perf_counter() - self._perf0, pose.found))
        self._publish(volume, t)

    def metrics(self, *, settle_s: float = 0.0) -> dict:
        """Volume count, skipped volumes, receive-to-pose latency percentiles (ms), found fractions.

        ``frames`` counts the volumes handed to the trackers; ``frames_untrackable`` the received ones
        they cannot search (:func:`echoguide.track.tracking_problem`: 2-D images, volumes under 4 voxels
        on an axis, grey scales with no 0-255 mapping) or that are no Volume at all (the source's
        ``invalid``: int32, several components), which are skipped. ``settle_s`` is accepted for symmetry with :meth:`~echoguide.runtime.servo_loop.RealtimeServo.metrics` (no robot: unused).
        """
        with self._lock:
            results = list(self._results)
        lat = percentiles([1e3 * (r[3] - r[2]) for r in results if r[4]])
        by = {name: percentiles([1e3 * (r[3] - r[2]) for r in results if r[0] == name and r[4]])
              for name in ("instrument", "target")}
        untrackable = self.frames_untrackable + int(getattr(self.source, "invalid", 0))  # + not even a Volume
        return {"frames": self.frames, "frames_untrackable": untrackable,
                "dropped_volumes": {k: v.overwritten for k, v in self._volumes.items()},
                "latency_ms_median": lat["median"], "latency_ms_p99": lat["p99"], "receive_to_pose_ms": lat,
                "latency_by_tracker_ms": by, "imaging_delay_ms": None, "found_fraction": found_fractions(results),
                "tip_error_rms_mm": None, "tracker_compute_ms": self._compute_percentiles()}

    def traces(self) -> dict:
        with self._lock:
            results = list(self._results)
        return {"t_s": np.empty(0), "error_mm": np.empty(0), "tip_axis_mm": np.empty(0), "target_axis_mm": np.empty(0),
                "results": np.asarray([r[1:] for r in results], dtype=float).reshape(-1, 4),
                "result_tracker": np.asarray([r[0] for r in results], dtype=object)}
