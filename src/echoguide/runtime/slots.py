"""A newest-value hand-off between threads, shared by the runtime and the stream transports.

Latest-value semantics (docs/ARCHITECTURE.md, "Real time"): a producer never blocks
and nothing queues; a slow consumer gets the newest value and the ones it
never saw are counted.
"""

from __future__ import annotations

import threading
import time

__all__ = ["LatestSlot"]


class LatestSlot:
    """A one-element, newest-value hand-off between threads.

    :meth:`put` replaces any value not yet taken (counted in
    :attr:`overwritten`); :meth:`get` waits, bounded, for a value newer than
    the last one taken.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._value = None
        self._has = False
        self._closed = False
        self.put_count = 0
        self.overwritten = 0

    def put(self, value) -> None:
        with self._cond:
            if self._has:
                self.overwritten += 1
            self._value, self._has = value, True
            self.put_count += 1
            self._cond.notify_all()

    def get(self, timeout: float):
        """The newest value, or None after ``timeout`` seconds or when closed."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._has and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            if not self._has:
                return None
            value, self._value, self._has = self._value, None, False
            return value

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
