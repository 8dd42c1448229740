"""A thread-safe inbox for OpenIGTLink test clients (a unique module name: the stream tests import it).

Waits end as soon as their messages are in, bounded by a generous ``WAIT_S``.
"""

from __future__ import annotations

import threading
import time

WAIT_S = 120.0


class Inbox:
    """``on_message`` callable of an IgtlClient: keeps every message, wakes waiters on each."""

    def __init__(self):
        self.cond = threading.Condition()
        self.messages = []

    def __call__(self, conn, msg):
        with self.cond:
            self.messages.append(msg)
            self.cond.notify_all()

    def wait_count(self, pred, n, timeout=WAIT_S):
        """The first ``n`` messages matching ``pred`` (fewer if ``timeout`` seconds ran out first)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                hit = [m for m in self.messages if pred(m)]
                left = deadline - time.monotonic()
                if len(hit) >= n or left <= 0:
                    return hit[:n]
                self.cond.wait(left)

    def wait_for(self, pred, timeout=WAIT_S):
        """The first message matching ``pred``, or None after ``timeout`` seconds."""
        hit = self.wait_count(pred, 1, timeout)
        return hit[0] if hit else None

    def take(self):
        """Every message so far, emptying the inbox."""
        with self.cond:
            out, self.messages = self.messages, []
        return out

    def clear(self):
        self.take()
