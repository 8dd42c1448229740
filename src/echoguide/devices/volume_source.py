"""The volume-source interface: 3-D ultrasound volumes with when they were acquired and received.

A scanner, an OpenIGTLink stream, a recording and the simulator all
implement :class:`VolumeSource`; the real-time loops
(:mod:`echoguide.runtime`) iterate one without knowing which it got.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from echoguide.volume import Volume

__all__ = ["SourceFrame", "VolumeSource"]


@dataclass(frozen=True)
class SourceFrame:
    """One acquired volume.

    Attributes
    ----------
    volume : Volume
        Voxels ``(nz, ny, nx)`` and ``us_from_ijk`` (the us frame, mm).
        ``volume.timestamp_s`` is on the source's own clock (a scanner's, a
        recording's); the loop uses :attr:`acquired_s` / :attr:`received_s`.
    truth : object or None
        Ground truth of a simulated volume (what it depicts), else None. A
        side channel for metrics and overlays: the loop passes it on unread.
    acquired_s : float or None
        Host clock (``time.perf_counter()``, s): the instant the volume
        depicts. None where the source cannot tell (an OpenIGTLink sender
        stamps volumes on its own clock); the loop then uses
        :attr:`received_s`.
    received_s : float or None
        Host clock (s): when the volume's last bytes arrived in this process.
        None: the loop stamps it when it takes the frame.
    """

    volume: Volume
    truth: Any = None
    acquired_s: float | None = None
    received_s: float | None = None


class VolumeSource(ABC):
    """A stream of volumes: iterate it for :class:`SourceFrame` objects, in acquisition order.

    Contract
    --------
    - Iteration blocks until the next volume is there, and ends when the
      source is exhausted or :meth:`close` is called (from any thread; a
      blocked iteration then returns within a fraction of a second).
    - Live sources hand out the newest volume: one that arrived while the
      consumer was busy replaces the one not yet taken (latest-value
      semantics); nothing queues without bound.
    - :meth:`start` is called once, before iterating, by a loop that keeps
      its own clock; ``epoch_s`` is that clock's zero on the host clock.
    - ``waits_only``: True (default) when iterating only waits for volumes
      made elsewhere (a scanner, a socket's thread, a file in memory);
      False when the volumes are computed in the iterating thread (the
      simulator rendering in this process), which a loop then must not run
      at a real-time priority.
    """

    waits_only: bool = True

    @property
    @abstractmethod
    def rate_hz(self) -> float:
        """Nominal volume rate (Hz)."""

    @abstractmethod
    def __iter__(self) -> Iterator[SourceFrame]:
        ...

    def start(self, epoch_s: float) -> None:
        """The loop's clock starts at host-clock ``epoch_s`` (s); default: nothing to do."""

    def close(self) -> None:
        """Release resources; iteration stops. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
