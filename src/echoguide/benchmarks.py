"""Benchmarks behind ``echoguide bench NAME --json``; each returns one JSON-able dict.

Every benchmark measures its baseline in the same run (here the plain-numpy
reference backend of the same simulator), so ratios survive a noisy machine.
Timings are wall-clock medians; numba compilation is excluded by a warm-up.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

__all__ = ["BENCHMARKS", "bench_sim"]


def _median_time_s(fn, n: int) -> list[float]:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return times


def _rate(scene, n_frames: int) -> dict:
    scene.simulate(0.0, 0)  # warm-up: numba compilation / cache load
    times = _median_time_s(lambda i: scene.simulate(0.04 * (i + 1), i + 1), n_frames)
    med = float(np.median(times))
    return {"volumes_per_s": round(1.0 / med, 2), "ms_median": round(1e3 * med, 2),
            "ms_p90": round(1e3 * float(np.percentile(times, 90)), 2), "frames": n_frames}


def bench_sim(*, quick: bool = False, threads: int = 1) -> dict:
    """Simulator throughput at the thesis size and the modern preset, numba vs numpy reference.

    ``threads`` numba threads (default 1: "one core of this 2-core machine").
    """
    import numba

    from echoguide.sim import MODERN_PROBE, THESIS_PROBE, make_scene

    prev = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        n = 5 if quick else 40
        scenes = {}
        for name in ("beating-heart", "tank", "servo-tank"):
            scenes[name] = _rate(make_scene(name, probe=THESIS_PROBE, seed=1), n)
        modern = _rate(make_scene("beating-heart", probe=MODERN_PROBE, seed=1), 2 if quick else 8)
        ref_scene = make_scene("beating-heart", probe=THESIS_PROBE, seed=1, backend="numpy")
        ref = _rate(ref_scene, 1 if quick else 3)
    finally:
        numba.set_num_threads(prev)
    headline = scenes["beating-heart"]
    return {
        "benchmark": "sim",
        "volumes_per_s": headline["volumes_per_s"],
        "scene": "beating-heart",
        "shape_xyz": list(THESIS_PROBE.shape_xyz),
        "target_volumes_per_s": 25.0,
        "numba_threads": int(threads),
        "scenes": scenes,
        "modern": {"shape_xyz": list(MODERN_PROBE.shape_xyz), "pyramidal": MODERN_PROBE.pyramidal, **modern},
        "baseline_numpy_reference": ref,
        "speedup_vs_numpy": round(headline["volumes_per_s"] / ref["volumes_per_s"], 1),
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numba": numba.__version__},
    }


BENCHMARKS = {"sim": bench_sim}
