"""Volume sources: an iterator of volumes at the probe's rate, each with its ground truth.

:class:`VolumeSource` is the interface every source implements (the
simulator here; the recording and OpenIGTLink sources of later modules):
iterate it to get :class:`SourceFrame` objects, in acquisition order, until
the source is exhausted or closed.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

from echoguide.sim.scenes import FrameTruth, Scene
from echoguide.volume import Volume

__all__ = ["SourceFrame", "VolumeSource", "SimulatedSource"]


@dataclass(frozen=True)
class SourceFrame:
    """One acquired volume; ``truth`` is None for sources without ground truth."""

    volume: Volume
    truth: FrameTruth | None = None


class VolumeSource(ABC):
    """A stream of volumes. Use as an iterator, ideally in a ``with`` block."""

    @property
    @abstractmethod
    def rate_hz(self) -> float:
        """Nominal volume rate."""

    @abstractmethod
    def __iter__(self) -> Iterator[SourceFrame]:
        ...

    def close(self) -> None:
        """Release resources; iteration stops. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
        t_wall0 = time.monotonic()
        n = 0
        while not self._closed and (self.n_frames is None or n < self.n_frames):
            t_s = self.time_of(n)
            if self.realtime:
                delay = t_wall0 + n / self.rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            sim = self.scene.simulate(t_s, n)
            yield SourceFrame(sim.volume, sim.truth)
            n += 1

    def close(self) -> None:
        self._closed = True
