"""The trackers in child processes, fed the newest volume through shared memory.

Why a process. The trackers are numba kernels glued by Python (about 3800
Python-level calls per volume for both). In the live loop their Python parts
share the GIL with the 1 kHz control loop, the simulator and the web server:
on the demo's 2-core machine a volume took 15.6 ms median (19.8 ms p90) in
the tracking thread, while the same trackers on the same volumes took 8.2 ms
(9.2 ms p90) in a separate process with the whole demo running beside it.
A child process has its own GIL. With ``parallel=True`` each tracker has its
own child and both work on a volume at once (8.6-10.5 ms median from a volume's
arrival to its poses in the demo, against 9.5-12 ms for one child running both).

Protocol (one :class:`multiprocessing.connection.Connection` per child, spawn
context): the parent copies a volume's voxels into a shared-memory block and
sends ``("track", shape, dtype, us_from_ijk, timestamp_s, frame_index,
exclude, field_of_view)``; the child copies them out (its trackers may keep the volume), runs the
instrument tracker (if it has one), sends ``("instrument", pose, (wall_s, cpu_s))``, runs the
target tracker (if it has one) with that pose (or ``exclude``) excluded, and sends ``("target", pose, (wall_s,
cpu_s))`` (:attr:`TrackerProcess.last_compute_s`). The parent sends
the next volume only after both answers, so the block is never written
while the child reads it. A larger volume replaces the block (``("shm",
name, size)``). A tracker exception travels back as ``("error", text)``
and is raised in the parent; a child that dies or stops answering within
``reply_timeout_s`` raises :class:`TrackerProcessError` there (the loop
then stops, and the robot with it). The child exits when told to, when its
connection closes, or when its parent is gone.
"""

from __future__ import annotations

import functools
import gc
import logging
import os
import pickle
import time
from collections.abc import Iterator
from multiprocessing import connection as mp_connection
from multiprocessing import shared_memory

import numpy as np

from echoguide.runtime import _child_process as child
from echoguide.runtime import scheduling
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["TrackerProcess", "TrackerProcessError"]


class TrackerProcessError(RuntimeError):
    """The tracker process failed, died or stopped answering."""


class TrackerProcess:
    """Run ``instrument_tracker`` and ``target_tracker`` on each volume in child processes.

    Parameters
    ----------
    instrument_tracker, target_tracker
        Picklable trackers (``update(volume)``, ``update(volume, exclude=pose)``,
        ``reset()``); the children work on copies, their state stays there.
    parallel : bool
        False: one child runs the instrument tracker and then the target
        tracker with that pose excluded. True: one child per tracker, both on
        the same volume at once; the target then excludes the ``exclude`` pose
        passed to :meth:`track` (the newest instrument pose the caller has).
    pin : bool or None
        With ``parallel`` on Linux, keep each child's main thread on its own
        half of the usable CPUs, and wake the child of the other half first.
        A pipe write wakes its reader on the writer's CPU; with a busy
        second CPU (the simulator there) both children then queued on the
        parent's CPU and ran one after the other. Measured with two 5 ms
        stand-in trackers beside a nice-10 load on 2 cores
        (``bench/tracker_wakeup.py``): both poses 12.2 ms after the send
        (median) unpinned, 9.7 ms pinned. In the demo the child that shares
        its CPU with the simulator is then the slower one. Default (None):
        pin when there are at least 2 usable CPUs.
    priority : int
        On Linux, 1-99: run each child's main thread under the real-time
        ``SCHED_FIFO`` policy at this priority (:attr:`real_time` says whether
        Linux granted it); 0 (default): the normal policy. Numba's worker
        threads, started by ``warm_up``, keep the normal policy (without a
        warm-up they start under the real-time one, at the first parallel
        kernel). A real-time child runs the moment a volume arrives, ahead of
        every normal thread (the simulator's included), so it never waits
        for a CPU behind them; it must stay below the control loop's priority.
    warm_up : Volume, optional
        Tracked once in each child before :meth:`start` returns, then the
        trackers are reset: numba kernels are loaded before the clock starts.
    start_timeout_s : float
        Bound on a child's start-up (imports, kernel loading, warm-up).
    reply_timeout_s : float
        Bound on each answer; a whole-volume re-detection takes ~0.1-0.3 s.
    """

    def __init__(self, instrument_tracker, target_tracker, *, parallel: bool = False, pin: bool | None = None,
                 priority: int = 0, warm_up: Volume | None = None, start_timeout_s: float = 120.0,
                 reply_timeout_s: float = 10.0) -> None:
        if not (start_timeout_s > 0 and reply_timeout_s > 0):
            raise ValueError("start_timeout_s and reply_timeout_s must be positive")
        if not isinstance(priority, int) or not 0 <= priority <= 99:
            raise ValueError(f"priority must be an int in [0, 99], got {priority!r}")
        self.priority = priority
        self.real_time = False
        """Whether every child's main thread runs under ``SCHED_FIFO`` (see ``priority``)."""
        self.parallel = bool(parallel)
        if self.parallel:
            self._blobs = [pickle.dumps((instrument_tracker, None, warm_up)),
                           pickle.dumps((None, target_tracker, warm_up))]
        else:
            self._blobs = [pickle.dumps((instrument_tracker, target_tracker, warm_up))]
        self.pin = pin
        self.cpu_sets: list[frozenset] = []
        """The children's CPU sets once pinned (empty: not pinned)."""
        self.start_timeout_s = float(start_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self._children: list[tuple] = []  # (process, connection)
        self._shm: shared_memory.SharedMemory | None = None
        self.last_compute_s: dict[str, tuple[float, float]] = {}
        """Per tracker, the newest volume's (wall, CPU) seconds in its child."""

    @property
    def running(self) -> bool:
        return bool(self._children) and all(p.is_alive() for p, _ in self._children)

    @property
    def pids(self) -> tuple[int, ...]:
        return tuple(p.pid for p, _ in self._children)

    def start(self) -> TrackerProcess:
        """Start the children and wait until they are ready (raises :class:`TrackerProcessError`)."""
        if self._children:
            raise RuntimeError("TrackerProcess already started")
        try:
            for i, blob in enumerate(self._blobs):
                self._children.append(child.spawn(_serve, (blob,), f"echoguide-trackers-{i}"))
            for proc, conn in self._children:
                kind, _, _ = self._receive(proc, conn, self.start_timeout_s, "start")
                if kind != "ready":
                    raise TrackerProcessError(f"tracker process sent {kind!r} instead of 'ready'")
            self._pin_children()
            if self.priority > 0:
                self.real_time = all(scheduling.real_time(self.priority, proc.pid) for proc, _ in self._children)
        except BaseException:
            self.close()
            raise
        return self

    def track(self, volume: Volume, exclude=None) -> Iterator[tuple[str, object]]:
        """Send one volume; yields ``("instrument", pose)`` and ``("target", pose)`` as they arrive.

        Sequential children answer in that order; parallel ones in either.
        ``exclude``: with ``parallel``, the instrument pose the target tracker
        excludes. Consume both answers before the next call (the shared
        block is reused).
        """
        if not self._children:
            raise RuntimeError("TrackerProcess is not running; call start()")
        data = np.ascontiguousarray(volume.voxels)
        if self._shm is None or self._shm.size < data.nbytes:
            self._replace_block(max(data.nbytes, 1))
        np.ndarray(data.shape, data.dtype, buffer=self._shm.buf)[...] = data
        msg = ("track", data.shape, data.dtype.str, np.asarray(volume.us_from_ijk, dtype=float),
               float(volume.timestamp_s), int(volume.frame_index), exclude if self.parallel else None,
               volume.field_of_view)
        for _, conn in self._in_wake_order():
            self._send(conn, msg)
        if not self.parallel:
            (proc, conn), = self._children
            for expected in ("instrument", "target"):
                yield self._answer(proc, conn, expected)
            return
        waiting = {conn: (proc, name) for (proc, conn), name in zip(self._children, ("instrument", "target"))}
        deadline = time.monotonic() + self.reply_timeout_s
        while waiting:
            ready = mp_connection.wait(list(waiting), max(0.0, deadline - time.monotonic()))
            if not ready:
                names = ", ".join(n for _, n in waiting.values())
                raise TrackerProcessError(f"tracker process did not answer ({names}) within {self.reply_timeout_s:g} s")
            for conn in ready:
                proc, name = waiting.pop(conn)
                yield self._answer(proc, conn, name)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the children (politely, then by force) and free the shared block. Idempotent."""
        child.stop(self._children, timeout_s)
        self._children = []
        self.real_time = False
        child.free_block(self._shm)
        self._shm = None

    def __enter__(self) -> TrackerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals
    def _pin_children(self) -> None:
        """Pin each parallel child's main thread (its numba threads, started at warm-up, stay free)."""
        if not self.parallel or self.pin is False or not hasattr(os, "sched_setaffinity"):
            return
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) < 2:
            return
        half = len(cpus) // 2
        sets = [frozenset(cpus[:half]), frozenset(cpus[half:])]
        try:
            for (proc, _), cpu_set in zip(self._children, sets):
                os.sched_setaffinity(proc.pid, cpu_set)
        except OSError as exc:  # e.g. a container that forbids it: leave them to the scheduler
            logger.warning("could not pin the tracker processes: %s", exc)
            return
        self.cpu_sets = sets

    def _in_wake_order(self) -> list[tuple]:
        """The children, the one pinned away from the calling thread's CPU first (see ``pin``)."""
        cpu = _current_cpu() if self.cpu_sets else None
        if cpu is None:
            return self._children
        return [c for c, s in zip(self._children, self.cpu_sets) if cpu not in s] + \
               [c for c, s in zip(self._children, self.cpu_sets) if cpu in s]

    def _replace_block(self, size: int) -> None:
        old = self._shm
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        for _, conn in self._children:
            self._send(conn, ("shm", self._shm.name, size))
        child.free_block(old)

    @staticmethod
    def _send(conn, msg) -> None:
        child.send(conn, msg, TrackerProcessError)

    def _answer(self, proc, conn, expected: str):
        kind, payload, timing = self._receive(proc, conn, self.reply_timeout_s, expected)
        if kind != expected:
            raise TrackerProcessError(f"tracker process sent {kind!r}, expected {expected!r}")
        self.last_compute_s[kind] = timing
        return kind, payload

    @staticmethod
    def _receive(proc, conn, timeout_s: float, what: str):
        msg = child.receive(proc, conn, timeout_s, what, TrackerProcessError)
        return msg[0], msg[1] if len(msg) > 1 else None, msg[2] if len(msg) > 2 else None


@functools.lru_cache(maxsize=1)
def _libc():
    import ctypes

    return ctypes.CDLL(None)


def _current_cpu() -> int | None:
    """The CPU the calling thread runs on (glibc's ``sched_getcpu``), or None where unavailable."""
    try:
        cpu = int(_libc().sched_getcpu())
    except (OSError, AttributeError):
        return None
    return cpu if cpu >= 0 else None


def warm_up_trackers(itrack, ttrack, volume: Volume | None, updates: int = 3) -> None:
    """Compile / load every numba kernel the trackers use before the clock starts, then reset them.

    One update only reaches the search (detection) paths; the second and later reach the tracking
    paths (a small region around the last pose, single-threaded kernels), which would otherwise
    compile on the first tracked volume of a run, seconds late; the Radon kernels a scene may reach
    later are compiled for every argument type first (:func:`~echoguide.track.kernels.compile_kernels`).
    Either tracker may be ``None``; ``volume`` None (no volume before the clock starts, an outside
    scanner): the kernels only.
    """
    from echoguide.track.kernels import compile_kernels

    compile_kernels()
    if volume is None:
        return
    for _ in range(updates):
        pose = itrack.update(volume) if itrack is not None else None
        if ttrack is not None:
            ttrack.update(volume, exclude=pose)
    for tracker in (itrack, ttrack):
        if tracker is not None:
            tracker.reset()


def _serve(conn, blob: bytes, parent_pid: int) -> None:
    """The child's loop (see the module docstring)."""
    itrack = ttrack = None

    def start():
        nonlocal itrack, ttrack
        itrack, ttrack, warm_up = pickle.loads(blob)
        warm_up_trackers(itrack, ttrack, warm_up)  # without a volume: the kernels only
        gc.collect()
        gc.freeze()  # a full collection would scan numba's objects, ~80 ms in the middle of a volume
        return ("ready", os.getpid())

    def handle(msg, shm):
        _, shape, dtype, us_from_ijk, t_s, frame_index, exclude, fov = msg
        voxels = np.ndarray(shape, np.dtype(dtype), buffer=shm.buf).copy()
        volume = Volume(voxels, us_from_ijk, timestamp_s=t_s, frame_index=frame_index, field_of_view=fov)
        if itrack is not None:
            w0, c0 = time.perf_counter(), time.thread_time()
            exclude = itrack.update(volume)
            conn.send(("instrument", exclude, (time.perf_counter() - w0, time.thread_time() - c0)))
        if ttrack is not None:
            w0, c0 = time.perf_counter(), time.thread_time()
            target = ttrack.update(volume, exclude=exclude)
            conn.send(("target", target, (time.perf_counter() - w0, time.thread_time() - c0)))

    child.serve(conn, parent_pid, start, handle)
