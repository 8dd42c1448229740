"""A bounded wait on a condition, for tests of threads and processes (it ends as soon as the condition holds)."""

from __future__ import annotations

import time


def wait_until(cond, what: str, timeout_s: float):
    """Poll ``cond()`` every 10 ms until it returns something truthy (returned), or raise after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"not within {timeout_s:g} s: {what}")
