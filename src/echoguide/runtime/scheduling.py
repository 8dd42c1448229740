"""Linux scheduling of the real-time loop's threads and child processes.

Both functions act on one thread id (a process' main thread has the
process id as its thread id). Linux applies a policy or a nice value to that
thread alone; threads it starts afterwards inherit it, threads it started
before keep theirs. Elsewhere, or where the system forbids the change, they
change nothing and say so (no exception): the loop then runs at the normal
policy.

``ECHOGUIDE_REALTIME=0`` in the environment turns every ``SCHED_FIFO``
request down (:func:`real_time` returns False): for a machine shared with
other real-time work, and for the test suite, whose tests run side by side
(Linux here may grant real-time threads the whole CPU,
``sched_rt_runtime_us`` = 1000000, so one test's real-time tracker
processes would starve another test's simulated robot for 100 ms and more).
"""

from __future__ import annotations

import logging
import os
import sys
import threading

logger = logging.getLogger(__name__)

REALTIME_ENV = "ECHOGUIDE_REALTIME"
"""The environment variable that turns real-time scheduling off when set to ``0``."""


def real_time(priority: int, tid: int | None = None) -> bool:
    """Ask Linux to run thread ``tid`` (default: the caller) under ``SCHED_FIFO`` at ``priority``.

    Returns whether it was granted. Needs root, ``CAP_SYS_NICE`` or an
    ``RLIMIT_RTPRIO`` of at least ``priority`` (e.g. ``ulimit -r``). A
    real-time thread runs the moment it wakes, ahead of every normal one,
    until it blocks or a higher real-time priority wakes. Linux keeps 5 % of
    each second for normal threads (``sched_rt_runtime_us``), so a runaway
    real-time thread slows the machine but does not lock it (where that
    share is configured; some kernels grant real-time threads all of it).
    Always False while ``ECHOGUIDE_REALTIME=0`` (see the module docstring).
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"priority must be in [1, 99], got {priority!r}")
    if os.environ.get(REALTIME_ENV, "1").strip() == "0":
        return False
    if not sys.platform.startswith("linux") or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(threading.get_native_id() if tid is None else tid, os.SCHED_FIFO,
                              os.sched_param(priority))
    except OSError:  # PermissionError without the privilege; EINVAL in some sandboxes; ESRCH: gone
        return False
    return True


def lower_priority(nice: int) -> None:
    """Lower the calling thread's CPU priority by ``nice`` (Linux only: elsewhere a no-op).

    Lowering needs no privilege.
    """
    if nice <= 0 or not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError as exc:  # e.g. a sandbox that forbids it: run at normal priority
        logger.warning("could not lower the thread's priority: %s", exc)
