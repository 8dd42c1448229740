"""runtime/scheduling.py: the SCHED_FIFO request, and ECHOGUIDE_REALTIME=0 turning it down."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from echoguide.runtime import scheduling

LINUX = sys.platform.startswith("linux") and hasattr(os, "sched_getscheduler")


def _in_a_thread(fn):
    """Run ``fn()`` on a new thread that only does that; returns (result, its policy afterwards)."""
    box = {}

    def run():
        box["result"] = fn()
        box["policy"] = os.sched_getscheduler(0) if LINUX else None  # 0: the calling thread

    th = threading.Thread(target=run)
    th.start()
    th.join(10.0)
    assert not th.is_alive()
    return box["result"], box["policy"]


@pytest.mark.skipif(not LINUX, reason="SCHED_FIFO is Linux's")
def test_the_request_is_granted_where_permitted_and_turned_down_by_the_environment(monkeypatch):
    monkeypatch.delenv(scheduling.REALTIME_ENV, raising=False)
    granted, policy = _in_a_thread(lambda: scheduling.real_time(1))
    assert (policy == os.SCHED_FIFO) == granted  # granted as root or with CAP_SYS_NICE, else refused quietly
    monkeypatch.setenv(scheduling.REALTIME_ENV, "0")
    granted, policy = _in_a_thread(lambda: scheduling.real_time(1))
    assert granted is False and policy == os.SCHED_OTHER


def test_the_test_suite_runs_without_real_time_threads():
    assert os.environ.get(scheduling.REALTIME_ENV) == "0"  # tests/conftest.py: tests share the CPUs
    assert scheduling.real_time(1) is False


def test_a_priority_out_of_range_is_refused():
    with pytest.raises(ValueError, match="priority"):
        scheduling.real_time(0)
