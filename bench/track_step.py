"""Per-volume cost of the trackers' steady state in the live demo's scene; prints one JSON object.

Workload: the closed-loop beating heart of ``echoguide demo``
(:func:`echoguide.pipeline.servo_heart_rig`, EKG-aided predictor, 25 volumes/s,
run in simulated time by :func:`echoguide.pipeline.simulate_servo`); the
volumes it renders are kept (cached in ``--volumes``, an ``.npz``), then
``InstrumentTracker.update(volume)`` and ``TargetTracker.update(volume,
exclude=instrument_pose)`` run over them as the demo's tracking thread does.
A first pass compiles the numba kernels and makes the first detections; the
trackers are then reset and the timed passes (``--repeats``) time every
volume in which both trackers were already tracking locally (the steady
state), per tracker and summed. One more pass under :mod:`cProfile` counts
the Python-level calls (functions and builtins, numpy's included) per
steady-state volume.

``--ref REF`` also measures the tracker code of a git revision (``git
archive REF src/echoguide`` in a temporary directory, run in a subprocess on
the same volumes, alternating with the current code), and compares the poses
of both (largest differences, found flags). The JSON's ``baseline_config``
says what the baseline ran (nothing without ``--ref``).

Usage::

    python bench/track_step.py [--volumes PATH] [--n-volumes 80] [--repeats 5] [--ref HEAD] [--load 1]

``--load N`` keeps N busy-looping processes running while timing: on the
demo's 2-core machine the control loop and the simulator share the CPUs with
the trackers (numba's parallel regions then wait for preempted threads).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import math
import os
import pstats
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 25.0


# --------------------------------------------------------------------------- workload
def make_workload(path: Path, n_volumes: int, bpm: float, seed: int) -> None:
    """Render the closed-loop heart servo and save its volumes (voxels, us_from_ijk, t) to ``path``."""
    from echoguide.experiments.servo import PREDICTOR_LEAD_S
    from echoguide.pipeline import PipelineTiming, servo_heart_rig, simulate_servo
    from echoguide.robot.predict import make_predictor
    from echoguide.robot.servo import UltrasoundServo
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    rig = servo_heart_rig(bpm=bpm, seed=seed)
    render = rig.scene.simulate
    vols: list = []

    def simulate(t_s, index=None):
        out = render(t_s, index)
        vols.append(out.volume)
        return out

    rig.scene.simulate = simulate
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm,
                            predictor=make_predictor("ekg-fourier"), lead_s=PREDICTOR_LEAD_S)
    simulate_servo(rig, n_volumes / RATE_HZ, servo=servo,
                   instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                   target_tracker=TargetTracker(), timing=PipelineTiming(rate_hz=RATE_HZ))
    model = InstrumentModel.from_instrument(rig.scene.instrument)
    np.savez_compressed(path, voxels=np.stack([v.voxels for v in vols]),
                        us_from_ijk=np.stack([np.asarray(v.us_from_ijk) for v in vols]),
                        t_s=np.array([v.timestamp_s for v in vols]),
                        instrument=json.dumps(_instrument_spec(rig.scene.instrument, model)))


def _instrument_spec(instrument, model) -> dict:
    lay = model.markers
    return {"diameter_mm": float(instrument.diameter_mm),
            "markers": None if lay is None else {f: _plain(getattr(lay, f)) for f in lay.__dataclass_fields__}}


def _plain(v):
    if isinstance(v, (tuple, list, np.ndarray)):
        return [_plain(x) for x in v]
    return float(v) if isinstance(v, (float, np.floating)) else v


def _load(path: Path):
    from echoguide.markers import MarkerLayout
    from echoguide.track import InstrumentModel
    from echoguide.volume import Volume

    z = np.load(path)
    spec = json.loads(str(z["instrument"]))
    lay = spec["markers"]
    if lay is not None:
        lay = MarkerLayout(**{k: tuple(v) if isinstance(v, list) else v for k, v in lay.items()})
    model = InstrumentModel(diameter_mm=spec["diameter_mm"], markers=lay)
    vols = [Volume(vox, a, timestamp_s=float(t)) for vox, a, t in zip(z["voxels"], z["us_from_ijk"], z["t_s"])]
    return model, vols


# --------------------------------------------------------------------------- one implementation
def _pass(model, vols, timed: bool):
    """Run both trackers over ``vols``: per-volume (steady, ms instrument, ms target) and the poses."""
    from echoguide.track import InstrumentTracker
    from echoguide.track.target import TargetTracker

    it, tt = InstrumentTracker(model), TargetTracker()
    rows, poses = [], []
    clock = time.perf_counter
    for v in vols:
        steady = it._line is not None and tt._lines is not None
        t0 = clock()
        ip = it.update(v)
        t1 = clock()
        tp = tt.update(v, exclude=ip)
        t2 = clock()
        rows.append((steady, 1e3 * (t1 - t0), 1e3 * (t2 - t1)))
        poses.append(_pose_record(ip, tp))
    return rows, poses


def _pose_record(ip, tp) -> dict:
    vec = lambda x: None if x is None else [float(c) for c in np.ravel(x)]  # noqa: E731
    return {"i_found": bool(ip.found), "i_status": ip.status, "i_tip": vec(ip.tip_mm), "i_dir": vec(ip.direction),
            "i_roll": None if ip.roll_rad is None else float(ip.roll_rad), "i_src": ip.tip_source,
            "i_ncc": float(ip.ncc), "i_score": float(ip.axis_score), "i_markers": vec(ip.markers),
            "t_found": bool(tp.found), "t_status": tp.status, "t_pos": vec(tp.position_mm),
            "t_normal": vec(tp.normal), "t_d1": vec(tp.direction1), "t_d2": vec(tp.direction2),
            "t_score": float(tp.score)}


def _calls_per_volume(model, vols, steady_idx) -> dict:
    """cProfile over one pass; total Python-level calls in the steady-state volumes / their number."""
    from echoguide.track import InstrumentTracker
    from echoguide.track.target import TargetTracker

    it, tt = InstrumentTracker(model), TargetTracker()
    steady = set(steady_idx)
    totals = {"instrument": 0, "target": 0}
    for k, v in enumerate(vols):
        prof = cProfile.Profile() if k in steady else None
        if prof is None:
            tt.update(v, exclude=it.update(v))
            continue
        prof.enable()
        ip = it.update(v)
        prof.disable()
        totals["instrument"] += pstats.Stats(prof).total_calls
        prof = cProfile.Profile()
        prof.enable()
        tt.update(v, exclude=ip)
        prof.disable()
        totals["target"] += pstats.Stats(prof).total_calls
    n = max(len(steady), 1)
    out = {k: round(c / n, 1) for k, c in totals.items()}
    out["sum"] = round((totals["instrument"] + totals["target"]) / n, 1)
    return out


def worker(volumes: Path, repeats: int, out: Path) -> None:
    """Time the echoguide found on sys.path; write {rows, poses, calls} to ``out``."""
    model, vols = _load(volumes)
    _pass(model, vols, timed=False)  # numba compilation, first detections
    runs = []
    for _ in range(repeats):
        rows, poses = _pass(model, vols, timed=True)
        runs.append(rows)
    steady_idx = [k for k, r in enumerate(runs[0]) if r[0]]
    calls = _calls_per_volume(model, vols, steady_idx)
    out.write_text(json.dumps({"runs": runs, "poses": poses, "calls": calls, "steady": steady_idx}))


# --------------------------------------------------------------------------- driver
def _stats(ms: np.ndarray) -> dict:
    return {"median_ms": round(float(np.median(ms)), 3), "p90_ms": round(float(np.percentile(ms, 90)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def summarise(runs: list, steady: list) -> dict:
    """Per-volume stats over the steady-state volumes, pooled over the repeats (per repeat: the median)."""
    arr = np.array([[r[1:] for r in run] for run in runs])[:, steady]  # (repeats, n, 2)
    inst, tgt = arr[..., 0], arr[..., 1]
    return {"instrument": _stats(inst.ravel()), "target": _stats(tgt.ravel()), "sum": _stats((inst + tgt).ravel()),
            "sum_median_per_repeat_ms": [round(float(np.median(x)), 3) for x in inst + tgt]}


def compare(a: list, b: list) -> dict:
    """Largest differences between two pose sequences (mm, rad / unit vectors) and flag mismatches."""
    flags = sum(x["i_found"] != y["i_found"] or x["t_found"] != y["t_found"] or x["i_src"] != y["i_src"]
                or x["i_status"] != y["i_status"] or x["t_status"] != y["t_status"] for x, y in zip(a, b))
    diff: dict = {}
    for key in ("i_tip", "i_dir", "i_roll", "i_ncc", "i_score", "i_markers", "t_pos", "t_normal", "t_d1", "t_d2",
                "t_score"):
        worst = 0.0
        for x, y in zip(a, b):
            u, v = x[key], y[key]
            if u is None or v is None:
                if (u is None) != (v is None):
                    worst = math.inf
                continue
            u, v = np.atleast_1d(u), np.atleast_1d(v)
            worst = max(worst, math.inf if u.shape != v.shape else float(np.max(np.abs(u - v))))
        diff[key] = worst
    return {"flag_mismatches": int(flags), "max_abs_diff": diff,
            "bit_identical": flags == 0 and all(v == 0.0 for v in diff.values())}


def _run_worker(src: Path, volumes: Path, repeats: int, tmp: Path, tag: str) -> dict:
    out = tmp / f"{tag}.json"
    env = {**os.environ, "PYTHONPATH": str(src) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    subprocess.run([sys.executable, __file__, "--worker", str(volumes), "--repeats", str(repeats), "--out", str(out)],
                   check=True, env=env, cwd=tmp)
    return json.loads(out.read_text())


def baseline_config(args, n_volumes: int, steady: list) -> dict:
    """What the baseline ran: the ``--ref`` revision's tracker code, or nothing without ``--ref``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.
    n_volumes : int
        Volumes of the workload (both sides run over all of them).
    steady : list of int
        Indices of the steady-state volumes the statistics of both sides are taken over.

    Returns
    -------
    dict
    """
    if args.ref is None:
        return {"implementation": None, "measured_in_this_run": False,
                "reason": "no --ref given: only the current code was timed"}
    return {"implementation": f"the tracker code of git revision {args.ref!r} (git archive {args.ref} "
                              "src/echoguide), in a subprocess of the same Python",
            "compared_with": "the working tree's tracker code, same subprocess harness",
            "calls": "InstrumentTracker(model).update(volume), then TargetTracker().update(volume, "
                     "exclude=instrument_pose), per volume, default arguments",
            "volumes": str(args.volumes), "n_volumes": int(n_volumes),
            "steady_state_volumes": len(steady),
            "steady_state": "volumes where both of the current code's trackers were tracking locally in its first "
                            "timed pass; both sides' statistics are over those same volumes",
            "repetitions_per_volume": args.repeats * args.rounds,
            "alternation": f"{args.rounds} round(s) of current then baseline workers, {args.repeats} timed passes "
                           "each, after an untimed pass (numba compilation, first detections)",
            "load_processes": args.load,
            "threads": {"numba": os.environ.get("NUMBA_NUM_THREADS", "default")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volumes", type=Path, default=Path(tempfile.gettempdir()) / "echoguide_track_step.npz",
                    help="cached workload (.npz), rendered when missing")
    ap.add_argument("--n-volumes", type=int, default=80)
    ap.add_argument("--bpm", type=float, default=90.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=1, help="alternations of current / --ref workers")
    ap.add_argument("--load", type=int, default=0,
                    help="busy-looping processes kept running meanwhile (the demo's other threads)")
    ap.add_argument("--ref", default=None, help="git revision whose tracker code is the baseline")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        worker(args.worker, args.repeats, args.out)
        return
    if not args.volumes.exists():
        make_workload(args.volumes, args.n_volumes, args.bpm, args.seed)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        base_src = None
        if args.ref is not None:
            tar = tmp / "ref.tar"
            subprocess.run(["git", "archive", "-o", str(tar), args.ref, "src/echoguide"], check=True, cwd=ROOT)
            with tarfile.open(tar) as t:
                t.extractall(tmp / "ref")
            base_src = tmp / "ref" / "src"
        current, baseline = [], []
        burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
        try:
            for _ in range(args.rounds):
                current.append(_run_worker(ROOT / "src", args.volumes, args.repeats, tmp, "current"))
                if base_src is not None:
                    baseline.append(_run_worker(base_src, args.volumes, args.repeats, tmp, "baseline"))
        finally:
            for b in burners:
                b.kill()
                b.wait()
    steady = current[0]["steady"]
    result = {"workload": {"volumes": len(current[0]["poses"]), "steady_state_volumes": len(steady),
                           "repeats": args.repeats * args.rounds, "load_processes": args.load,
                           "numba_threads": os.environ.get("NUMBA_NUM_THREADS", "default"),
                           "path": str(args.volumes)},
              "current": {**summarise([r for c in current for r in c["runs"]], steady),
                          "python_calls_per_volume": current[0]["calls"]}}
    if baseline:
        result["baseline"] = {"ref": args.ref, **summarise([r for c in baseline for r in c["runs"]], steady),
                              "python_calls_per_volume": baseline[0]["calls"]}
        result["equivalence"] = compare(baseline[0]["poses"], current[0]["poses"])
    result["baseline_config"] = baseline_config(args, len(current[0]["poses"]), steady)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
