"""LatestSlot: the newest-value hand-off between threads."""

from __future__ import annotations

import threading

from echoguide.runtime.slots import LatestSlot


def test_latest_slot_keeps_only_the_newest_and_bounds_the_wait():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None  # bounded wait, nothing there
    for v in range(5):
        slot.put(v)
    assert slot.get(timeout=0.01) == 4 and slot.overwritten == 4
    assert slot.get(timeout=0.01) is None
    got = []
    th = threading.Thread(target=lambda: got.append(slot.get(timeout=5.0)))
    th.start()
    slot.put("new")
    th.join(5.0)
    assert got == ["new"]
