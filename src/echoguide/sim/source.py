"""The simulator as a volume source: volumes at the probe's rate, each with its ground truth.

:class:`SimulatedSource` implements :class:`echoguide.devices.VolumeSource`
(the interface, with the recording and OpenIGTLink sources of
:mod:`echoguide.stream.sources` beside it): iterate it to get
:class:`~echoguide.devices.SourceFrame` objects, in acquisition order, until
it is exhausted or closed. The truth rides on ``SourceFrame.truth`` (a
:class:`~echoguide.sim.FrameTruth`), the side channel.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

from echoguide.devices.volume_source import SourceFrame, VolumeSource
from echoguide.sim.scenes import Scene

__all__ = ["SimulatedSource"]


class SimulatedSource(VolumeSource):
    """Volumes rendered by a simulated scene at the probe's rate.

    Parameters
    ----------
    scene : Scene
    n_frames : int or None
        Number of volumes (None: until ``close()``).
    start_s : float
        Acquisition time of the first volume; volume n is acquired at
        ``start_s + n / rate_hz``.
    realtime : bool
        Pace the iteration with the wall clock (sleep until each volume's
        time is due); False yields as fast as volumes render (simulated time).
    """

    waits_only = False  # it renders in the iterating thread

    def __init__(self, scene: Scene, *, n_frames: int | None = None, start_s: float = 0.0,
                 realtime: bool = False) -> None:
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
        if n_frames is not None and (int(n_frames) != n_frames or n_frames < 0):
            raise ValueError(f"n_frames must be a non-negative int or None, got {n_frames!r}")
        if not math.isfinite(start_s):
            raise ValueError(f"start_s must be finite, got {start_s}")
        self.scene = scene
        self.n_frames = None if n_frames is None else int(n_frames)
        self.start_s = float(start_s)
        self.realtime = bool(realtime)
        self._closed = False

    @property
    def rate_hz(self) -> float:
        return self.scene.probe.rate_hz

    def time_of(self, frame_index: int) -> float:
        return self.start_s + frame_index / self.rate_hz

    def __len__(self) -> int:
        if self.n_frames is None:
            raise TypeError("an unbounded SimulatedSource has no length")
        return self.n_frames

    def __iter__(self) -> Iterator[SourceFrame]:
        t_wall0 = time.perf_counter()
        n = 0
        while not self._closed and (self.n_frames is None or n < self.n_frames):
            t_s = self.time_of(n)
            due = t_wall0 + n / self.rate_hz
            if self.realtime:
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            sim = self.scene.simulate(t_s, n)
            if self.realtime:  # paced on the host clock: the volume depicts the instant it was due
                yield SourceFrame(sim.volume, sim.truth, acquired_s=due, received_s=time.perf_counter())
            else:
                yield SourceFrame(sim.volume, sim.truth)
            n += 1

    def close(self) -> None:
        self._closed = True
