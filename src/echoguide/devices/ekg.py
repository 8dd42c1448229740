"""The EKG interface: the times of the patient's R-peaks, as a patient monitor or an EKG amplifier reports them.

The motion predictors (:mod:`echoguide.robot.predict`) phase the heart's
motion on the R-peaks; the loop polls the source once per control step and
hands each new peak to the servo.

A device that streams raw EKG samples instead (an amplifier over Lab
Streaming Layer, say) implements this interface by running an R-peak
detector on its samples; the detection delay (the detector's look-ahead and
the transport) is then part of its timing, and the predictor compensates
only for what it is told.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

__all__ = ["EkgSource"]


class EkgSource(ABC):
    """R-peak times, as they are detected.

    Contract
    --------
    - :meth:`poll` returns the R-peaks detected since the previous call,
      oldest first, each the time the R-wave occurred (s, host clock,
      ``time.perf_counter()``), not the time it was detected. It never
      blocks: it is called from the 1 kHz control thread, and returns an
      empty sequence when nothing is new.
    - A peak is reported at most once, and after it occurred.
    - :meth:`start` is called once before the first poll, with the loop's
      clock zero on the host clock.
    """

    @abstractmethod
    def poll(self) -> Sequence[float]:
        """R-peak times (s, host clock) detected since the previous call; empty if none."""

    def start(self, epoch_s: float) -> None:
        """The loop's clock starts at host-clock ``epoch_s`` (s); default: nothing to do."""

    def close(self) -> None:
        """Release resources. Idempotent."""
