"""How soon both tracker processes start and finish a volume, pinned or not; prints one JSON object.

Workload: :class:`echoguide.tracker_process.TrackerProcess` with
``parallel=True`` and two stand-in trackers that each spin ``--work-ms`` of
CPU per volume (no numba, no tracking: only the hand-off is measured), fed
a demo-sized volume (204 x 48 x 128 uint8) every 40 ms. Beside it, unless
``--no-load``, a process at nice 10 keeps one CPU ~75 % busy, as the
simulated scanner does in ``echoguide demo``. For each layout (``pin=True``:
each child's main thread on its own half of the CPUs, the other half's
child woken first; ``pin=False``: the scheduler places them), alternating
over ``--rounds``: the delay from the send to each child's start, and to
both poses back (median, p90, p99 over the volumes after the first 10).
The baseline is the unpinned layout; the JSON's ``baseline_config`` says
exactly what both layouts ran.

Usage::

    python bench/tracker_wakeup.py [--volumes 150] [--rounds 3] [--work-ms 5] [--no-load]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

_HOG = ("import os, time\nos.nice(10)\nwhile True:\n    t = time.monotonic()\n"
        "    while time.monotonic() - t < 0.03:\n        pass\n    time.sleep(0.01)\n")


class SpinTracker:
    """Stand-in tracker: spins ``work_ms`` of its own CPU time; returns when it started (monotonic s)."""

    def __init__(self, work_ms: float) -> None:
        self.work_s = work_ms / 1e3

    def update(self, volume, exclude=None) -> float:
        t0 = time.monotonic()
        c0 = time.thread_time()
        while time.thread_time() - c0 < self.work_s:
            pass
        return t0

    def reset(self) -> None:
        pass


def _one_layout(pin: bool, n: int, work_ms: float) -> np.ndarray:
    from echoguide.tracker_process import TrackerProcess
    from echoguide.volume import Volume

    vol = Volume(np.zeros((204, 48, 128), np.uint8), np.eye(4))
    rows = []
    with TrackerProcess(SpinTracker(work_ms), SpinTracker(work_ms), parallel=True, pin=pin, warm_up=vol) as tp:
        for _ in range(n):
            t_send = time.monotonic()
            got = dict(tp.track(vol))
            rows.append((got["instrument"] - t_send, got["target"] - t_send, time.monotonic() - t_send))
            time.sleep(max(0.0, 0.04 - (time.monotonic() - t_send)))
    return 1e3 * np.asarray(rows[10:])


def _stats(x: np.ndarray) -> dict:
    return {k: round(float(np.percentile(x, q)), 3) for k, q in (("median_ms", 50), ("p90_ms", 90), ("p99_ms", 99))}


def baseline_config(args, cpus: int) -> dict:
    """What the baseline (``pin=False``) and the compared layout (``pin=True``) ran.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.
    cpus : int
        CPUs this process may run on.

    Returns
    -------
    dict
    """
    return {"implementation": "echoguide.tracker_process.TrackerProcess(SpinTracker(work_ms), SpinTracker(work_ms), "
                              "parallel=True, pin=False, warm_up=volume): the scheduler places the children",
            "compared_with": "the same with pin=True, alternating with it in every round",
            "trackers": f"SpinTracker: {args.work_ms:g} ms of its own CPU time per volume (no numba, no tracking)",
            "volume": "zeros, 204 x 48 x 128 uint8, identity us_from_ijk, sent every 40 ms",
            "n_volumes": {"per_run": args.volumes, "timed_per_run": args.volumes - 10,
                          "timed_total": (args.volumes - 10) * args.rounds},
            "repetitions": {"rounds": args.rounds, "per_volume": 1},
            "load": None if args.no_load else "one process at nice 10, busy 30 ms of every 40 ms",
            "threads": {"cpus": cpus}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volumes", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--work-ms", type=float, default=5.0)
    ap.add_argument("--no-load", action="store_true")
    args = ap.parse_args()
    if args.volumes < 20 or args.rounds < 1 or args.work_ms <= 0:
        ap.error("--volumes >= 20, --rounds >= 1 and --work-ms > 0")
    hog = None if args.no_load else subprocess.Popen([sys.executable, "-c", _HOG])
    runs: dict[str, list] = {"pinned": [], "unpinned": []}
    try:
        for _ in range(args.rounds):
            for name, pin in (("unpinned", False), ("pinned", True)):
                runs[name].append(_one_layout(pin, args.volumes, args.work_ms))
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    out = {"workload": {"volumes_per_run": args.volumes, "rounds": args.rounds, "work_ms": args.work_ms,
                        "nice10_load": not args.no_load, "cpus": cpus},
           "baseline_config": baseline_config(args, cpus)}
    for name, parts in runs.items():
        a = np.concatenate(parts)
        out[name] = {"instrument_start": _stats(a[:, 0]), "target_start": _stats(a[:, 1]),
                     "both_poses": _stats(a[:, 2])}
    out["both_poses_median_ratio_unpinned_over_pinned"] = round(
        out["unpinned"]["both_poses"]["median_ms"] / out["pinned"]["both_poses"]["median_ms"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
