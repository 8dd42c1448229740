#!/usr/bin/env python3
"""Run the README's test command several times in a row while ``stress-ng`` loads every core.

A flaky test costs a whole submission, so the suite has to pass on a machine
that is busy with something else. This script is the check::

    python tools/stress_suite.py              # 5 runs under `stress-ng --cpu 2 --timeout 0`
    python tools/stress_suite.py --runs 2 --cpu 0 -- -m "not slow"   # no load, quick subset

It prints, after each run, its outcome and duration; at the end, the pass
count and the 15 slowest tests over all runs (the slowest time each reached),
and with ``--json`` one JSON object with the same. The exit status is 0 only
if every run passed.

``stress-ng`` is Debian's package (``apt-get install stress-ng``); the load is
stopped when the script ends, however it ends. Arguments after ``--`` go to
pytest.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _parse_junit(path: Path) -> tuple[dict, dict]:
    """(counts, {test id: seconds}) from one pytest JUnit XML file."""
    root = ET.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    counts = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    times = {}
    for case in root.iter("testcase"):
        times[f"{case.get('classname', '')}::{case.get('name', '')}"] = float(case.get("time", 0.0))
    return counts, times


def _start_load(cpu: int):
    if cpu <= 0:
        return None
    exe = shutil.which("stress-ng")
    if exe is None:
        sys.exit("stress_suite: stress-ng not found (Debian: apt-get install stress-ng), or use --cpu 0")
    return subprocess.Popen([exe, "--cpu", str(cpu), "--timeout", "0", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def _stop_load(proc) -> None:
    if proc is None or proc.poll() is not None:
        return
    import os

    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="runs in a row (default 5)")
    parser.add_argument("--cpu", type=int, default=2, help="stress-ng CPU workers (default 2; 0: no load)")
    parser.add_argument("--slowest", type=int, default=15, help="how many slowest tests to list (default 15)")
    parser.add_argument("--json", action="store_true", help="also print one JSON object at the end")
    parser.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")

    load = _start_load(args.cpu)
    runs, slowest = [], {}
    try:
        with tempfile.TemporaryDirectory(prefix="echoguide-stress-") as tmp:
            for k in range(args.runs):
                xml = Path(tmp) / f"run{k}.xml"
                cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                       *args.pytest_args]
                t0 = time.monotonic()
                proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                wall = time.monotonic() - t0
                tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
                counts, times = _parse_junit(xml) if xml.exists() else ({}, {})
                for test, s in times.items():
                    slowest[test] = max(s, slowest.get(test, 0.0))
                passed = proc.returncode == 0
                runs.append({"run": k + 1, "passed": passed, "returncode": proc.returncode,
                             "wall_s": round(wall, 1), "summary": tail, **counts})
                print(f"run {k + 1}/{args.runs}: {'PASS' if passed else 'FAIL'} in {wall:.0f} s  ({tail})",
                      flush=True)
                if not passed:  # keep the failing output: it is what a flake looks like
                    failed_log = ROOT / f"stress_suite_run{k + 1}.log"
                    failed_log.write_text(proc.stdout)
                    print(f"  output kept in {failed_log}", flush=True)
    finally:
        _stop_load(load)

    n_pass = sum(r["passed"] for r in runs)
    top = sorted(slowest.items(), key=lambda kv: kv[1], reverse=True)[: args.slowest]
    print(f"\n{n_pass} of {len(runs)} runs passed (load: stress-ng --cpu {args.cpu})" if args.cpu
          else f"\n{n_pass} of {len(runs)} runs passed (no load)")
    print(f"slowest {len(top)} tests (the longest each took over the runs):")
    for test, s in top:
        print(f"  {s:7.1f} s  {test}")
    if args.json:
        print(json.dumps({"runs": runs, "passed_runs": n_pass, "stress_ng_cpu": args.cpu,
                          "slowest_tests_s": [{"test": t, "s": round(s, 2)} for t, s in top]}))
    return 0 if n_pass == len(runs) else 1


if __name__ == "__main__":
    sys.exit(main())
