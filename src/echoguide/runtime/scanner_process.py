"""A servo rig's simulated scanner in a child process, rendering on request into shared memory.

Why a process. The simulator stands in for the ultrasound scanner, a
separate machine in real use, and runs at a low CPU priority so that it
never delays the trackers or the control loop. In the real-time loop's own
process its Python glue (about 5 ms of each 30 ms volume) holds the GIL,
which the 1 kHz control loop and the tracker hand-off then wait for, and a
low-priority thread preempted while holding it holds up every thread of the
process. Measured in the demo on a 2-core VM (two A/B pairs of 20 s runs):
late control steps 3,400-3,500 with the simulator in a thread, 2,500 with
it here; the receive-to-pose latency did not change measurably, and the
rare 50-190 ms control stalls seen in either layout remained (their cause
is not known; see ``docs/runtime.md``).

Protocol (one :class:`multiprocessing.connection.Connection`, spawn
context). The child builds its own rig with ``rig_factory()`` (the same
rig as the parent's: :func:`rig_fingerprint` lets the caller check),
renders one volume to load its kernels and answers ``("ready", shape,
dtype, fingerprint)``; the parent creates a shared-memory block of that
size and sends ``("shm", name)``. Each ``("render", t_s, frame_index,
wrist_mm)`` poses the instrument for that true wrist position
(:meth:`~echoguide.sim.rigs.ServoRig.placement_for_wrist`), renders the
scene at ``t_s``, writes the voxels into the block and answers
``("volume", us_from_ijk, truth, wall_s, field_of_view)``; the parent copies the voxels
out before it asks for the next volume. A render exception travels back as
``("error", text)``; a child that dies or stops answering within
``reply_timeout_s`` raises :class:`ScannerProcessError`. The child exits
when told to, when its connection closes, or when its parent is gone.
"""

from __future__ import annotations

import gc
import os
import time
from multiprocessing import shared_memory

import numpy as np

from echoguide.runtime import _child_process as child
from echoguide.volume import Volume

__all__ = ["ScannerProcess", "ScannerProcessError", "rig_fingerprint"]


class ScannerProcessError(RuntimeError):
    """The scanner process failed, died or stopped answering."""


def rig_fingerprint(rig) -> tuple:
    """What two copies of a rig built alike share: probe grid, start wrist, target path, first R-peaks."""
    def r(x):
        return tuple(np.round(np.asarray(x, dtype=float).ravel(), 9).tolist())

    peaks = () if rig.r_peaks_s is None else r(rig.r_peaks_s[:8])
    path = r([rig.target_center_us(t) for t in (0.0, 0.37, 1.1)])
    return tuple(int(n) for n in rig.scene.probe.shape_zyx), r(rig.wrist0_mm), path, peaks


class ScannerProcess:
    """Render a servo rig's scene in a child process.

    Parameters
    ----------
    rig_factory : callable
        Picklable, no arguments, returns a :class:`~echoguide.sim.rigs.ServoRig`
        (e.g. ``functools.partial(servo_heart_rig, bpm=60.0, seed=0)``).
    nice : int
        The child lowers its CPU priority by this much (Linux; 0 to 19).
    threads : int
        numba threads of the child's simulator.
    start_timeout_s, reply_timeout_s : float
        Bounds on the start-up (imports, rig, first render) and on each volume.
    """

    def __init__(self, rig_factory, *, nice: int = 10, threads: int = 1, start_timeout_s: float = 120.0,
                 reply_timeout_s: float = 10.0) -> None:
        if not callable(rig_factory):
            raise TypeError("rig_factory must be callable")
        if not isinstance(nice, int) or not 0 <= nice <= 19:
            raise ValueError(f"nice must be an int in [0, 19], got {nice!r}")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int, got {threads!r}")
        if not (start_timeout_s > 0 and reply_timeout_s > 0):
            raise ValueError("start_timeout_s and reply_timeout_s must be positive")
        self.rig_factory = rig_factory
        self.nice = nice
        self.threads = threads
        self.start_timeout_s = float(start_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.fingerprint: tuple | None = None
        """The child's :func:`rig_fingerprint`, once started."""
        self.last_render_s = float("nan")
        """Wall time (s) of the newest render in the child."""
        self._child: tuple | None = None  # (process, connection)
        self._shm: shared_memory.SharedMemory | None = None
        self._shape: tuple[int, ...] = ()
        self._dtype = np.dtype(np.uint8)

    @property
    def running(self) -> bool:
        return self._child is not None and self._child[0].is_alive()

    def start(self) -> ScannerProcess:
        """Start the child and wait until it has rendered once (raises :class:`ScannerProcessError`)."""
        if self._child is not None:
            raise RuntimeError("ScannerProcess already started")
        try:
            self._child = child.spawn(_serve, (self.rig_factory, self.nice, self.threads), "echoguide-scanner")
            kind, shape, dtype, fingerprint = child.receive(*self._child, self.start_timeout_s, "start",
                                                            ScannerProcessError)
            if kind != "ready":
                raise ScannerProcessError(f"scanner process sent {kind!r} instead of 'ready'")
            self._shape, self._dtype, self.fingerprint = tuple(shape), np.dtype(dtype), fingerprint
            size = max(1, int(np.prod(self._shape)) * self._dtype.itemsize)
            self._shm = shared_memory.SharedMemory(create=True, size=size)
            child.send(self._child[1], ("shm", self._shm.name), ScannerProcessError)
        except BaseException:
            self.close()
            raise
        return self

    def render(self, t_s: float, frame_index: int, wrist_mm):
        """The scene at ``t_s`` with the instrument held by the true wrist position ``wrist_mm`` (robot frame, mm).

        Returns a :class:`~echoguide.sim.SimulatedVolume` whose voxels the caller owns.
        """
        from echoguide.sim import SimulatedVolume

        if self._child is None:
            raise RuntimeError("ScannerProcess is not running; call start()")
        w = np.asarray(wrist_mm, dtype=float).reshape(3)
        proc, conn = self._child
        child.send(conn, ("render", float(t_s), int(frame_index), w), ScannerProcessError)
        kind, us_from_ijk, truth, wall_s, fov = child.receive(proc, conn, self.reply_timeout_s, "render",
                                                              ScannerProcessError)
        if kind != "volume":
            raise ScannerProcessError(f"scanner process sent {kind!r}, expected 'volume'")
        self.last_render_s = wall_s
        voxels = np.ndarray(self._shape, self._dtype, buffer=self._shm.buf).copy()
        return SimulatedVolume(Volume(voxels, us_from_ijk, timestamp_s=float(t_s), frame_index=int(frame_index),
                                      field_of_view=fov), truth)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the child and free the shared block. Idempotent."""
        if self._child is not None:
            child.stop([self._child], timeout_s)
            self._child = None
        child.free_block(self._shm)
        self._shm = None

    def __enter__(self) -> ScannerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _serve(conn, rig_factory, nice: int, threads: int, parent_pid: int) -> None:
    """The child's loop (see the module docstring)."""
    rig = first = None

    def start():
        nonlocal rig, first
        if nice > 0:
            try:
                os.nice(nice)  # the whole process, and the numba threads it starts
            except (AttributeError, OSError):
                pass
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        rig = rig_factory()
        first = rig.scene.simulate(0.0, 0).volume  # loads the kernels
        gc.collect()
        gc.freeze()
        return ("ready", first.voxels.shape, first.voxels.dtype.str, rig_fingerprint(rig))

    def handle(msg, shm):
        _, t_s, frame_index, wrist_mm = msg
        w0 = time.perf_counter()
        rig.hold(rig.placement_for_wrist(wrist_mm, t_s))
        sim = rig.scene.simulate(t_s, frame_index)
        vox = sim.volume.voxels
        if vox.shape != first.voxels.shape or vox.dtype != first.voxels.dtype:
            raise ValueError(f"volume {vox.shape} {vox.dtype} does not fit the block "
                             f"({first.voxels.shape} {first.voxels.dtype})")
        np.ndarray(vox.shape, vox.dtype, buffer=shm.buf)[...] = vox
        conn.send(("volume", np.asarray(sim.volume.us_from_ijk), sim.truth, time.perf_counter() - w0,
                   sim.volume.field_of_view))

    child.serve(conn, parent_pid, start, handle)
