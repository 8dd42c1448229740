"""Both trackers in a child process, fed the newest volume through shared memory.

Why a process. The trackers are numba kernels glued by Python (about 3800
Python-level calls per volume for both). In the live loop their Python parts
share the GIL with the 1 kHz control loop, the simulator and the web server:
on the demo's 2-core machine a volume took 15.6 ms median (19.8 ms p90) in
the tracking thread, while the same trackers on the same volumes took 8.2 ms
(9.2 ms p90) in a separate process with the whole demo running beside it.
A child process has its own GIL.

Protocol (one :class:`multiprocessing.connection.Connection`, spawn
context): the parent copies a volume's voxels into a shared-memory block and
sends ``("track", shape, dtype, us_from_ijk, timestamp_s, frame_index)``;
the child copies them out (its trackers may keep the volume), runs the
instrument tracker, sends ``("instrument", pose)``, runs the target tracker
with that pose excluded, and sends ``("target", pose)``. The parent sends
the next volume only after both answers, so the block is never written
while the child reads it. A larger volume replaces the block (``("shm",
name, size)``). A tracker exception travels back as ``("error", text)``
and is raised in the parent; a child that dies or stops answering within
``reply_timeout_s`` raises :class:`TrackerProcessError` there (the loop
then stops, and the robot with it). The child exits when told to, when its
connection closes, or when its parent is gone.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import traceback
from collections.abc import Iterator
from multiprocessing import shared_memory

import numpy as np

from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["TrackerProcess", "TrackerProcessError"]


class TrackerProcessError(RuntimeError):
    """The tracker process failed, died or stopped answering."""


class TrackerProcess:
    """Run ``instrument_tracker`` then ``target_tracker`` on each volume in a child process.

    Parameters
    ----------
    instrument_tracker, target_tracker
        Picklable trackers (``update(volume)``, ``update(volume, exclude=pose)``,
        ``reset()``); the child works on copies, their state stays in the child.
    warm_up : Volume, optional
        Tracked once in the child before :meth:`start` returns, then the
        trackers are reset: numba kernels are loaded before the clock starts.
    start_timeout_s : float
        Bound on the child's start-up (imports, kernel loading, warm-up).
    reply_timeout_s : float
        Bound on each answer; a whole-volume re-detection takes ~0.1-0.3 s.
    """

    def __init__(self, instrument_tracker, target_tracker, *, warm_up: Volume | None = None,
                 start_timeout_s: float = 120.0, reply_timeout_s: float = 10.0) -> None:
        if not (start_timeout_s > 0 and reply_timeout_s > 0):
            raise ValueError("start_timeout_s and reply_timeout_s must be positive")
        self._blob = pickle.dumps((instrument_tracker, target_tracker, warm_up))
        self.start_timeout_s = float(start_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self._proc = None
        self._conn = None
        self._shm: shared_memory.SharedMemory | None = None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def start(self) -> "TrackerProcess":
        """Start the child and wait until it is ready (raises :class:`TrackerProcessError`)."""
        if self._proc is not None:
            raise RuntimeError("TrackerProcess already started")
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, self._blob, os.getpid()), name="echoguide-trackers",
                                 daemon=True)
        self._proc.start()
        child.close()
        try:
            kind, _ = self._receive(self.start_timeout_s, "start")
        except BaseException:
            self.close()
            raise
        if kind != "ready":
            self.close()
            raise TrackerProcessError(f"tracker process sent {kind!r} instead of 'ready'")
        return self

    def track(self, volume: Volume) -> Iterator[tuple[str, object]]:
        """Send one volume; yields ``("instrument", pose)`` and then ``("target", pose)`` as they arrive.

        Consume both before the next call (the shared block is reused).
        """
        if self._conn is None:
            raise RuntimeError("TrackerProcess is not running; call start()")
        data = np.ascontiguousarray(volume.voxels)
        if self._shm is None or self._shm.size < data.nbytes:
            self._replace_block(max(data.nbytes, 1))
        np.ndarray(data.shape, data.dtype, buffer=self._shm.buf)[...] = data
        self._send(("track", data.shape, data.dtype.str, np.asarray(volume.us_from_ijk, dtype=float),
                    float(volume.timestamp_s), int(volume.frame_index)))
        for expected in ("instrument", "target"):
            kind, payload = self._receive(self.reply_timeout_s, expected)
            if kind != expected:
                raise TrackerProcessError(f"tracker process sent {kind!r}, expected {expected!r}")
            yield kind, payload

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the child (politely, then by force) and free the shared block. Idempotent."""
        if self._conn is not None:
            try:
                self._conn.send(("stop",))
            except (OSError, ValueError):
                pass
        if self._proc is not None:
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                logger.warning("tracker process did not stop in %.1f s; terminating it", timeout_s)
                self._proc.terminate()
                self._proc.join(timeout_s)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def __enter__(self) -> "TrackerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals
    def _replace_block(self, size: int) -> None:
        old = self._shm
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._send(("shm", self._shm.name, size))
        if old is not None:
            old.close()
            old.unlink()

    def _send(self, msg) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            raise TrackerProcessError(f"tracker process unreachable: {exc}") from exc

    def _receive(self, timeout_s: float, what: str):
        try:
            if not self._conn.poll(timeout_s):
                raise TrackerProcessError(f"tracker process did not answer ({what}) within {timeout_s:g} s")
            msg = self._conn.recv()
        except (EOFError, OSError) as exc:
            code = None if self._proc is None else self._proc.exitcode
            raise TrackerProcessError(f"tracker process died ({what}; exit code {code})") from exc
        if msg[0] == "error":
            raise TrackerProcessError(f"tracker failed in the tracker process:\n{msg[1]}")
        return msg[0], msg[1] if len(msg) > 1 else None


def _serve(conn, blob: bytes, parent_pid: int) -> None:
    """The child's loop (see the module docstring)."""
    shm = None
    try:
        itrack, ttrack, warm_up = pickle.loads(blob)
        if warm_up is not None:
            ttrack.update(warm_up, exclude=itrack.update(warm_up))
            itrack.reset()
            ttrack.reset()
        conn.send(("ready", os.getpid()))
        while True:
            if not conn.poll(1.0):
                if os.getppid() != parent_pid:  # orphaned: the parent died without closing us
                    return
                continue
            msg = conn.recv()
            if msg[0] == "stop":
                return
            if msg[0] == "shm":
                if shm is not None:
                    shm.close()
                # the parent owns and unlinks the block (a spawned child shares the parent's
                # resource tracker, so attaching here registers nothing new)
                shm = shared_memory.SharedMemory(name=msg[1])
                continue
            _, shape, dtype, us_from_ijk, t_s, frame_index = msg
            try:
                voxels = np.ndarray(shape, np.dtype(dtype), buffer=shm.buf).copy()
                volume = Volume(voxels, us_from_ijk, timestamp_s=t_s, frame_index=frame_index)
                pose = itrack.update(volume)
                conn.send(("instrument", pose))
                conn.send(("target", ttrack.update(volume, exclude=pose)))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except (EOFError, OSError, KeyboardInterrupt):
        return
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except OSError:
            pass
    finally:
        if shm is not None:
            shm.close()
