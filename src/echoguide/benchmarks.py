"""Benchmarks behind ``echoguide bench NAME --json``; each returns one JSON-able dict.

Every benchmark measures its baseline in the same run and on the same
volumes as echoguide's side (the plain-numpy reference backend of the same
simulator or ray caster, the thesis' exhaustive grid search, the RANSAC
peer), so each ratio is like for like and survives a noisy machine. Each
result's ``baseline_config`` says exactly what the baseline ran: its
implementation and parameters, the volumes it was timed on and how many,
the repetitions, early ray termination and threads. Timings are wall-clock
medians; numba compilation and lazy imports are excluded by an untimed
warm-up.
"""

from __future__ import annotations

import math
import os
import platform
import time
import types
from typing import TYPE_CHECKING
from pathlib import Path

import numpy as np

if TYPE_CHECKING:
    from echoguide.track.instrument import SearchWindow

__all__ = ["BENCHMARKS", "bench_sim", "bench_track", "bench_target", "bench_render", "physics_set_folder"]

#: the thesis' grid search as a detector (section 3.2.4) and in its tracking window
_EXHAUSTIVE_DETECT = types.MappingProxyType({"spatial_step_voxels": 5, "angular_step_deg": 10.0, "step_mm": 0.5})
_EXHAUSTIVE_WINDOW = types.MappingProxyType({"spatial_step_voxels": 1, "angular_step_deg": 2.0, "step_mm": 0.5,
                                             "window_voxels": 5, "window_deg": 10.0})


def _stage(progress, text: str) -> None:
    """Tell ``progress`` (a ``callable(str)`` or None) which phase starts."""
    if progress is not None:
        progress(text)


def _times_s(fn, n: int) -> list[float]:
    """Wall-clock seconds of ``fn(i)`` for ``i`` in ``range(n)``.

    Parameters
    ----------
    fn : callable
        Called with the repetition index.
    n : int
        Number of calls.

    Returns
    -------
    list of float
        One duration per call, in call order.
    """
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return times


def _timed_ms(fn, *args, **kwargs) -> tuple[float, object]:
    """One call of ``fn(*args, **kwargs)``: its wall-clock time in milliseconds and its result."""
    t0 = time.perf_counter()
    result = fn(*args, **kwargs)
    return 1e3 * (time.perf_counter() - t0), result


def _sig(x: float, digits: int = 3) -> float:
    """``x`` rounded to ``digits`` significant digits (a small ratio stays positive)."""
    return float(f"{float(x):.{digits}g}")


def _paired_ms(echoguide_ms, baseline_ms) -> dict:
    """echoguide's and a baseline's per-volume times over the same volumes: medians, counts and their ratio.

    Parameters
    ----------
    echoguide_ms, baseline_ms : sequence of float
        One time per volume (milliseconds), both over the same volumes.

    Returns
    -------
    dict
        ``echoguide_ms_median``, ``echoguide_n_volumes``, ``baseline_ms_median``,
        ``baseline_n_volumes`` and ``speedup`` (baseline median / echoguide median);
        the medians and the speedup are None where no volume was timed.

    Raises
    ------
    ValueError
        If the two sides were timed on different numbers of volumes.
    """
    a, b = list(echoguide_ms), list(baseline_ms)
    if len(a) != len(b):
        raise ValueError(f"echoguide timed on {len(a)} volumes, the baseline on {len(b)}: not like for like")
    ma = float(np.median(a)) if a else None
    mb = float(np.median(b)) if b else None
    return {"echoguide_ms_median": None if ma is None else _sig(ma, 4), "echoguide_n_volumes": len(a),
            "baseline_ms_median": None if mb is None else _sig(mb, 4), "baseline_n_volumes": len(b),
            "speedup": _sig(mb / ma) if ma else None}


def _frame_times_s(scene, n_frames: int) -> list[float]:
    """Seconds to simulate frames ``i = 1..n_frames`` at ``t = 0.04 i`` s, after an untimed warm-up frame at t = 0.

    Parameters
    ----------
    scene : echoguide.sim.Scene
    n_frames : int

    Returns
    -------
    list of float
        One duration per frame, frame 1 first (the warm-up compiles numba / loads its cache).
    """
    scene.simulate(0.0, 0)
    return _times_s(lambda i: scene.simulate(0.04 * (i + 1), i + 1), n_frames)


def _rate(times_s) -> dict:
    """Throughput figures of per-volume durations (seconds): volumes/s of the median, median and p90 in ms."""
    med = float(np.median(times_s))
    return {"volumes_per_s": round(1.0 / med, 2), "ms_median": round(1e3 * med, 2),
            "ms_p90": round(1e3 * float(np.percentile(times_s, 90)), 2), "frames": len(times_s)}


def _sim_baseline_config(n_volumes: int, threads: int) -> dict:
    """What ``bench sim``'s numpy baseline ran.

    Parameters
    ----------
    n_volumes : int
        Frames the numpy reference simulated (timed), the same frames as the numba side's ratio uses.
    threads : int
        numba threads of echoguide's side.

    Returns
    -------
    dict
    """
    return {"implementation": "echoguide.sim.make_scene('beating-heart', probe=THESIS_PROBE, seed=1, "
                              "backend='numpy'): the plain-numpy reference of the same simulator",
            "compared_with": "the same scene, probe and seed with backend='numba'",
            "volumes": "frames i = 1..n_volumes at t = 0.04 i s (after one untimed warm-up frame at t = 0), "
                       "the first n_volumes of the numba side's frames",
            "n_volumes": int(n_volumes), "repetitions_per_volume": 1,
            "ratio": "speedup_vs_numpy = median numpy time / median numba time over those same frames",
            "threads": {"baseline": "numpy: no explicit parallelism (BLAS at its default thread count)",
                        "echoguide_numba": int(threads)}}


def bench_sim(*, quick: bool = False, threads: int = 1, progress=None) -> dict:
    """Simulator throughput at the thesis size and the modern preset, numba vs numpy reference.

    Parameters
    ----------
    quick : bool, optional
        Few frames (smoke test).
    threads : int, optional
        numba threads (default 1: "one core of this 2-core machine").
    progress : callable(str), optional
        Told each phase as it starts (see :func:`_stage`).

    Returns
    -------
    dict
        ``speedup_vs_numpy`` compares the two backends on the same frames of the
        same scene; ``baseline_config`` says what the numpy reference ran.
    """
    import numba

    from echoguide.sim import MODERN_PROBE, THESIS_PROBE, make_scene

    prev = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        n = 5 if quick else 40
        times = {}
        for name in ("beating-heart", "tank", "servo-tank"):
            _stage(progress, f"{name}, {n} volumes")
            times[name] = _frame_times_s(make_scene(name, probe=THESIS_PROBE, seed=1), n)
        _stage(progress, "modern preset")
        modern = _rate(_frame_times_s(make_scene("beating-heart", probe=MODERN_PROBE, seed=1), 2 if quick else 8))
        n_ref = 1 if quick else 3
        _stage(progress, f"numpy reference, {n_ref} volume(s)")
        ref_times = _frame_times_s(make_scene("beating-heart", probe=THESIS_PROBE, seed=1, backend="numpy"), n_ref)
    finally:
        numba.set_num_threads(prev)
    scenes = {name: _rate(t) for name, t in times.items()}
    headline = scenes["beating-heart"]
    same_frames = _paired_ms([1e3 * t for t in times["beating-heart"][:n_ref]], [1e3 * t for t in ref_times])
    return {
        "benchmark": "sim",
        "volumes_per_s": headline["volumes_per_s"],
        "scene": "beating-heart",
        "shape_xyz": list(THESIS_PROBE.shape_xyz),
        "target_volumes_per_s": 25.0,
        "numba_threads": int(threads),
        "scenes": scenes,
        "modern": {"shape_xyz": list(MODERN_PROBE.shape_xyz), "pyramidal": MODERN_PROBE.pyramidal, **modern},
        "baseline_numpy_reference": {**_rate(ref_times), "same_frames": same_frames},
        "speedup_vs_numpy": same_frames["speedup"],
        "baseline_config": _sim_baseline_config(n_ref, threads),
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numba": numba.__version__},
    }


BENCHMARKS = {"sim": bench_sim}


def _angle_tip_errors(direction, tip, truth) -> tuple[float, float]:
    from echoguide import geometry

    ang = math.degrees(float(geometry.line_angle_rad(direction, truth.instrument_direction)))
    return ang, float(np.linalg.norm(np.asarray(tip) - truth.instrument_tip_mm))


def _rms(values) -> float | None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return round(float(np.sqrt(np.mean(v * v))), 3) if v.size else None


def _crop_to_box(volume, lo_mm, hi_mm):
    """The part of ``volume`` covering the us-frame box ``[lo_mm, hi_mm]``, as a Volume in the same us frame.

    Parameters
    ----------
    volume : echoguide.Volume
    lo_mm, hi_mm : (3,) array_like
        Opposite corners of the box, us frame, mm.

    Returns
    -------
    echoguide.Volume
        The voxels of the index box covering the box's 8 corners (clipped to the
        grid, at least 2 voxels along each axis), with ``us_from_ijk`` shifted so
        that every voxel keeps its us-frame position.
    """
    from echoguide.volume import Volume

    lo, hi = np.asarray(lo_mm, dtype=float), np.asarray(hi_mm, dtype=float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    ijk = volume.ijk_from_us_points(corners)
    nz, ny, nx = volume.voxels.shape
    size = np.array([nx, ny, nz])
    start = np.clip(np.floor(ijk.min(axis=0)).astype(int), 0, size - 2)
    stop = np.clip(np.ceil(ijk.max(axis=0)).astype(int) + 1, start + 2, size)
    shift = np.eye(4)
    shift[:3, 3] = start
    return Volume(volume.voxels[start[2]:stop[2], start[1]:stop[1], start[0]:stop[0]], volume.us_from_ijk @ shift,
                  timestamp_s=volume.timestamp_s, frame_index=volume.frame_index,
                  field_of_view=volume.field_of_view)


def _ransac_in_window(volume, window: SearchWindow):
    """The RANSAC peer as an ROI tracker: :func:`~echoguide.track.ransac.ransac_line` on the window's box.

    Parameters
    ----------
    volume : echoguide.Volume
    window : echoguide.track.instrument.SearchWindow
        echoguide's window around the previous pose; the candidate voxels are
        those of its box (the peer's brightest fraction of the box's voxels).

    Returns
    -------
    RansacLine or None
    """
    from echoguide.track.ransac import ransac_line

    lo, hi = window.box_mm()
    return ransac_line(_crop_to_box(volume, lo, hi), seed=0)


def _exhaustive_in_window(volume, window: SearchWindow, length_mm: float):
    """The thesis' tracking search: the exhaustive grid in its +-5 voxel, +-10 degree window around ``window``.

    Parameters
    ----------
    volume : echoguide.Volume
    window : echoguide.track.instrument.SearchWindow
        Its centre and direction are the previous segment's.
    length_mm : float
        Radon segment length (the model's, as ``InstrumentTracker(search="exhaustive")`` uses).

    Returns
    -------
    echoguide.track.search.Line
    """
    from echoguide.track.radon import RadonSampler
    from echoguide.track.search import exhaustive_grid_search

    return exhaustive_grid_search(RadonSampler(volume), length_mm, center_mm=window.center_mm,
                                  direction=window.direction, **_EXHAUSTIVE_WINDOW)


def _exhaustive_detect(volume, length_mm: float):
    """The thesis' detection search: the exhaustive grid over the whole volume (no refinement, no gate)."""
    from echoguide.track.radon import RadonSampler
    from echoguide.track.search import exhaustive_grid_search

    return exhaustive_grid_search(RadonSampler(volume), length_mm, **_EXHAUSTIVE_DETECT)


def _warm_up_detectors(volume, model) -> None:
    """Compile / load every numba kernel and lazy import the track benchmark times, untimed.

    Runs echoguide's detection and one local update, the RANSAC peer (whole
    volume and in the window) and the exhaustive search (coarsely over the
    whole volume, then in the window) on ``volume``.

    Parameters
    ----------
    volume : echoguide.Volume
    model : echoguide.track.InstrumentModel
    """
    from echoguide.track import InstrumentTracker
    from echoguide.track.radon import RadonSampler
    from echoguide.track.ransac import ransac_line
    from echoguide.track.search import exhaustive_grid_search

    tracker = InstrumentTracker(model)
    tracker.detect(volume)
    window = tracker.search_window()
    tracker.update(volume)
    ransac_line(volume, seed=0)
    exhaustive_grid_search(RadonSampler(volume), model.segment_length_mm, spatial_step_voxels=20)
    if window is not None:
        _ransac_in_window(volume, window)
        _exhaustive_in_window(volume, window, model.segment_length_mm)


def _time_detectors(volume, model, *, exhaustive: bool) -> dict:
    """Whole-volume detection on one volume by echoguide, the RANSAC peer and (optionally) the exhaustive search.

    Parameters
    ----------
    volume : echoguide.Volume
    model : echoguide.track.InstrumentModel
    exhaustive : bool
        Also time the thesis' exhaustive grid search (seconds per volume).

    Returns
    -------
    dict
        ``name: (milliseconds, result)`` for ``"echoguide"`` (a fresh
        :class:`~echoguide.track.InstrumentTracker`'s ``detect``), ``"ransac"``
        (:func:`~echoguide.track.ransac.ransac_line`, seed 0) and, if asked, ``"exhaustive"``;
        each timed once.
    """
    from echoguide.track import InstrumentTracker
    from echoguide.track.ransac import ransac_line

    out = {"echoguide": _timed_ms(InstrumentTracker(model).detect, volume),
           "ransac": _timed_ms(ransac_line, volume, seed=0)}
    if exhaustive:
        out["exhaustive"] = _timed_ms(_exhaustive_detect, volume, model.segment_length_mm)
    return out


def _sweep_trials(quick: bool) -> tuple[tuple, int, list]:
    """The Fig. 3.5 protocol's angles, positions and ``(instrument name, Instrument, trial)`` list, both instruments."""
    from echoguide.sim import Instrument, tank_protocol

    phis = (0, 30, 60) if quick else (0, 10, 20, 30, 40, 50, 60)
    n_pos = 2 if quick else 5
    trials = [(name, inst, trial)
              for name, inst in (("tape_steel", Instrument(diameter_mm=5.2, material="tape_steel")),
                                 ("anchor_driver", Instrument.anchor_driver()))
              for trial in tank_protocol(phis_deg=phis, n_positions=n_pos)]
    return phis, n_pos, trials


def _tank_sweep(quick: bool) -> tuple[dict, list[dict]]:
    """Fig. 3.5 protocol for tape-coated steel and the marker anchor driver: tracker vs RANSAC peer, and timings.

    Each sweep volume is detected by echoguide and by the RANSAC peer (both
    timed); an evenly spaced subset (1 volume with ``quick``, else 10) is also
    searched by the thesis' exhaustive grid. An untimed warm-up on each
    instrument's first volume comes first.

    Parameters
    ----------
    quick : bool
        3 angles x 2 positions instead of 7 x 5.

    Returns
    -------
    sweep : dict
        Accuracy per instrument, ``phis_deg`` and ``positions``.
    timings : list of dict
        Per volume, in sweep order: ``echoguide`` and ``ransac`` milliseconds,
        ``ransac_points`` (the peer's candidate voxels) and, on the subset, ``exhaustive``.
    """
    from echoguide.sim import TankScene
    from echoguide.track import InstrumentModel

    phis, n_pos, trials = _sweep_trials(quick)
    exhaustive_at = set(np.linspace(0, len(trials) - 1, 1 if quick else 10).round().astype(int).tolist())
    models = {}
    acc: dict = {}
    timings = []
    for index, (name, inst, trial) in enumerate(trials):
        sim = TankScene(inst, trial.pose, seed=100 + trial.position_index).simulate(0.0)
        if name not in models:
            models[name] = InstrumentModel.from_instrument(inst)
            _warm_up_detectors(sim.volume, models[name])
            acc[name] = {"angs": [], "tips": [], "r_angs": [], "r_tips": [], "lost": 0, "misid": 0,
                         "markers": inst.markers is not None}
        a = acc[name]
        res = _time_detectors(sim.volume, models[name], exhaustive=index in exhaustive_at)
        (detect_ms, pose), (ransac_ms, line) = res["echoguide"], res["ransac"]
        row = {"echoguide": detect_ms, "ransac": ransac_ms, "ransac_points": None if line is None else line.n_points}
        if "exhaustive" in res:
            row["exhaustive"] = res["exhaustive"][0]
        timings.append(row)
        if pose.found:
            ang, tip = _angle_tip_errors(pose.direction, pose.tip_mm, sim.truth)
            a["angs"].append(ang)
            a["tips"].append(tip)
            if pose.markers is not None and sim.truth.instrument_markers_mm is not None:
                if np.max(np.linalg.norm(pose.markers - sim.truth.instrument_markers_mm, axis=1)) > 1.5:
                    a["misid"] += 1
        else:
            a["lost"] += 1
        if line is not None:
            ang, tip = _angle_tip_errors(line.direction, line.tip_mm, sim.truth)
            a["r_angs"].append(ang)
            a["r_tips"].append(tip)
    out = {}
    for name, a in acc.items():
        angs, tips, n = a["angs"], a["tips"], len(a["angs"]) + a["lost"]
        out[name] = {"trials": n, "lost": a["lost"], "angle_rms_deg": _rms(angs),
                     "angle_max_deg": round(max(angs), 3) if angs else None, "tip_rms_mm": _rms(tips),
                     "tip_max_mm": round(max(tips), 3) if tips else None,
                     "marker_misidentifications": a["misid"] if a["markers"] else None,
                     "ransac_angle_rms_deg": _rms(a["r_angs"]), "ransac_tip_rms_mm": _rms(a["r_tips"]),
                     "ransac_failures": n - len(a["r_angs"])}
    out["phis_deg"] = list(phis)
    out["positions"] = n_pos
    return out, timings


def _tracking_sequence(scene, n_frames: int, model, window_baselines=()) -> tuple[dict, list[dict]]:
    """Track a sequence with ``update()``: errors against ground truth, timing, locks and re-inits.

    A frame is *windowed* when the tracker entered it with a previous pose and
    found the instrument by its local search (status ``"tracking"``: no
    whole-volume re-detection); ``update_ms_*`` are over those frames, and the
    window baselines run on them, on the same window around the same previous
    pose, right after echoguide's update.

    Parameters
    ----------
    scene : echoguide.sim.Scene
    n_frames : int
    model : echoguide.track.InstrumentModel
    window_baselines : sequence of (name, fn, every), optional
        ``fn(volume, window)`` (a :class:`~echoguide.track.instrument.SearchWindow`) is timed on every
        ``every``-th windowed frame (the first one included).

    Returns
    -------
    summary : dict
    windowed : list of dict
        Per windowed frame: ``update_ms``, ``truth`` and, where it ran, ``name: (ms, result)``
        for each window baseline.
    """
    from echoguide.sim import SimulatedSource
    from echoguide.track import InstrumentTracker

    tracker = InstrumentTracker(model)
    angs, tips, statuses, false_locks, windowed = [], [], [], 0, []
    for frame in SimulatedSource(scene, n_frames=n_frames):
        window = tracker.search_window()
        ms, pose = _timed_ms(tracker.update, frame.volume)
        statuses.append(pose.status)
        if window is not None and pose.status == "tracking":
            row = {"update_ms": ms, "truth": frame.truth}
            for name, fn, every in window_baselines:
                if len(windowed) % every == 0:
                    row[name] = _timed_ms(fn, frame.volume, window)
            windowed.append(row)
        if pose.found:
            a, t = _angle_tip_errors(pose.direction, pose.tip_mm, frame.truth)
            angs.append(a)
            tips.append(t)
            if a > 10.0 or t > 10.0:
                false_locks += 1  # a pose far from the instrument: locked onto something else
    upd = [r["update_ms"] for r in windowed]
    return {"frames": n_frames, "tracked_frames": sum(s != "lost" for s in statuses),
            "lost_frames": statuses.count("lost"), "false_locks": false_locks, "reinit_count": tracker.reinit_count,
            "angle_rms_deg": _rms(angs), "tip_rms_mm": _rms(tips), "windowed_frames": len(windowed),
            "update_ms_median": round(float(np.median(upd)), 3) if upd else None,
            "update_ms_p99": round(float(np.percentile(upd, 99)), 3) if upd else None}, windowed


def _window_comparison(windowed: list[dict], name: str) -> dict:
    """echoguide's windowed updates vs baseline ``name`` on the same windowed frames (:func:`_paired_ms`)."""
    rows = [r for r in windowed if name in r]
    return _paired_ms([r["update_ms"] for r in rows], [r[name][0] for r in rows])


def _ransac_window_quality(windowed: list[dict]) -> dict:
    """How the windowed RANSAC peer did on its frames: failures, axis angle RMS vs truth, candidate voxels.

    The angle is that of its line (the shaft's leading surface, parallel to the axis).
    """
    from echoguide import geometry

    lines = [(r["ransac"][1], r["truth"]) for r in windowed if "ransac" in r]
    found = [(line, truth) for line, truth in lines if line is not None]
    angs = [math.degrees(float(geometry.line_angle_rad(line.direction, truth.instrument_direction)))
            for line, truth in found]
    return {"failures": len(lines) - len(found), "angle_rms_deg": _rms(angs),
            "candidate_points_median": float(np.median([line.n_points for line, _ in found])) if found else None}


def _track_baseline_config(*, detect: dict, exhaustive_detect: dict, ransac_window: dict, exhaustive_window: dict,
                           exhaustive_every: int, length_mm: float, numba_threads: int) -> dict:
    """What each of ``bench track``'s baselines (and echoguide's side of each ratio) ran.

    Parameters
    ----------
    detect, exhaustive_detect, ransac_window, exhaustive_window : dict
        The :func:`_paired_ms` comparisons (their volume counts are quoted).
    exhaustive_every : int
        The exhaustive window search ran on every this-many-th windowed frame.
    length_mm : float
        Radon segment length of the exhaustive searches.
    numba_threads : int

    Returns
    -------
    dict
    """
    ransac = _ransac_config()
    sweep = ("the tank sweep's volumes (tank_sweep: phis_deg x positions of the Fig. 3.5 protocol, tape_steel then "
             "anchor_driver), one simulated volume per trial")
    windowed = ("the servo-tank sequence's windowed frames: those echoguide entered with a previous pose and tracked "
                "locally (status 'tracking', no whole-volume re-detection); the baseline runs right after "
                "echoguide's update on the same volume, around the same previous pose")
    ransac_threads = "one Python thread (numpy / scikit-image; BLAS at its default thread count)"
    return {
        "timing": "time.perf_counter around one call per volume (ms); each ratio is the baseline's median over "
                  "its volumes / echoguide's median over the same volumes; numba compilation and lazy imports "
                  "excluded by an untimed warm-up on each instrument's first sweep volume",
        "ransac_detect": {"function": ransac["function"], "arguments": ransac["arguments"],
                          "input": "the whole volume", "volumes": sweep, "n_volumes": detect["baseline_n_volumes"],
                          "repetitions_per_volume": 1, "threads": ransac_threads,
                          "compared_with": "echoguide_detect on the same volumes"},
        "ransac_window": {"function": ransac["function"], "arguments": ransac["arguments"],
                          "input": "the voxels of echoguide's first tracking window around its previous segment "
                                   "(InstrumentTracker.search_window().box_mm(): the segment's ends +- "
                                   "(0.5 L tan 12 deg + r + 6 mm), L the segment's length, r the shaft radius), "
                                   "cropped; brightest_fraction is of the box's voxels (an ROI-RANSAC tracker); "
                                   "the crop is timed",
                          "volumes": windowed, "n_volumes": ransac_window["baseline_n_volumes"],
                          "repetitions_per_volume": 1, "threads": ransac_threads,
                          "compared_with": "echoguide_window on the same frames"},
        "exhaustive_detect": {"function": "echoguide.track.search.exhaustive_grid_search",
                              "arguments": {"length_mm": length_mm, **_EXHAUSTIVE_DETECT},
                              "stage": "the search alone (no refinement, gate, extent or markers; echoguide's side "
                                       "includes them)",
                              "input": "the whole volume",
                              "volumes": "an evenly spaced subset of " + sweep,
                              "n_volumes": exhaustive_detect["baseline_n_volumes"], "repetitions_per_volume": 1,
                              "threads": {"numba": numba_threads},
                              "compared_with": "echoguide_detect on the same subset"},
        "exhaustive_window": {"function": "echoguide.track.search.exhaustive_grid_search",
                              "arguments": {"length_mm": length_mm, **_EXHAUSTIVE_WINDOW},
                              "stage": "the search alone (no refinement, gate, extent or markers)",
                              "input": "the thesis' window around echoguide's previous segment (its centre and "
                                       "direction)",
                              "volumes": ("all of " if exhaustive_every == 1 else f"every {exhaustive_every}th of ")
                                         + windowed,
                              "n_volumes": exhaustive_window["baseline_n_volumes"], "repetitions_per_volume": 1,
                              "threads": {"numba": numba_threads},
                              "compared_with": "echoguide_window on the same frames"},
        "echoguide_detect": {"call": "InstrumentTracker(InstrumentModel.from_instrument(instrument)).detect(volume), "
                                     "a fresh tracker per volume (whole volume)",
                             "threads": {"numba": numba_threads}},
        "echoguide_window": {"call": "InstrumentTracker.update(volume) with a previous pose: the thesis' window "
                                     "widened to +-3.6 mm, +-12 deg, then the wider +-7 mm, +-20 deg local search "
                                     "where that finds nothing",
                             "threads": {"numba": numba_threads}},
    }


#: environment variable naming another folder of labelled volumes for ``physics_set``
PHYSICS_SET_ENV = "ECHOGUIDE_PHYSICS_SET"


def physics_set_folder() -> Path:
    """The physics validation set: ``$ECHOGUIDE_PHYSICS_SET``, else ``validation/physics/volumes`` of the checkout.

    The default is located relative to the source tree (``src/echoguide`` -> the
    repository root); an installed wheel has no such folder.
    """
    override = os.environ.get(PHYSICS_SET_ENV)
    if override:
        return Path(override)
    import echoguide

    return Path(echoguide.__file__).resolve().parents[2] / "validation" / "physics" / "volumes"


def _ransac_config() -> dict:
    """The RANSAC peer as :mod:`echoguide.validation.evaluate` runs it (its defaults read from its signature)."""
    import inspect

    from echoguide.track.ransac import ransac_line

    defaults = {name: p.default for name, p in inspect.signature(ransac_line).parameters.items()
                if p.default is not inspect.Parameter.empty}
    defaults["seed"] = 0
    return {"function": "echoguide.track.ransac.ransac_line", "arguments": defaults, "seed": 0,
            "tip_and_axis": "its line (the bright leading surface) is moved one shaft radius (the label's "
                            "diameter_mm / 2) away from the probe, along -e1 of echoguide.geometry.roll_reference "
                            "(us -z made perpendicular to the line), before its errors are taken, as the tracker "
                            "moves its own",
            "false_poses": "not counted: the peer has no gate and returns a line on every volume"}


def _physics_set(quick: bool) -> dict:
    """``echoguide validate``'s figures on the physics validation set, default trackers and the RANSAC peer.

    Top level: :func:`echoguide.validation.summarize` of every evaluated volume
    (its ``ransac`` sub-object holds the peer's figures on the same volumes, in
    this run); ``by_field_of_view``: the same per field-of-view kind
    (:func:`echoguide.validation.summarize_by_field_of_view` without its
    ``"all"``, which is the top level). ``quick`` evaluates every 4th volume.
    ``{"folder": ..., "skipped": reason}`` where the set cannot be read.
    """
    from echoguide.io import RecordingError
    from echoguide.validation import LabelError, evaluate, load_labelled_folder, summarize_by_field_of_view

    folder = physics_set_folder()
    if not folder.is_dir():
        if os.environ.get(PHYSICS_SET_ENV):
            why = f"${PHYSICS_SET_ENV} names {folder}, which is not a folder"
        else:
            why = (f"no physics validation set at {folder}: it is part of a source checkout, not of an installed "
                   f"wheel (set ${PHYSICS_SET_ENV} to a folder of labelled volumes)")
        return {"folder": str(folder), "skipped": why}
    try:
        volumes = load_labelled_folder(folder)
    except (LabelError, RecordingError, OSError) as exc:
        return {"folder": str(folder), "skipped": f"cannot read the physics validation set: {exc}"}
    chosen = volumes[::4] if quick else volumes
    t0 = time.perf_counter()
    results = evaluate(chosen)
    seconds = time.perf_counter() - t0
    by_fov = summarize_by_field_of_view(results)
    summary = by_fov.pop("all")
    out = {"folder": str(folder), "volumes": len(results), "volumes_in_set": len(volumes)}
    if quick:
        out["subset"] = "every 4th volume"
    out.update({k: v for k, v in summary.items() if k != "volumes"})
    out["by_field_of_view"] = by_fov
    out["baseline_config"] = _ransac_config()
    out["evaluate_s"] = round(seconds, 1)
    return out


def bench_track(*, quick: bool = False, progress=None) -> dict:
    """Instrument tracking: speed (tracker vs the thesis' exhaustive search vs RANSAC) and accuracy.

    Tank sweep (Fig. 3.5 protocol) for tape-coated steel and the marker anchor
    driver, a servo-tank sequence with the instrument moving (update timing),
    a beating-heart sequence (robustness: false locks, re-initialisations),
    and ``physics_set``: accuracy on the independent physics validation set
    (volumes not made by echoguide's simulator; :func:`_physics_set`).

    Every speed ratio is like for like: ``speedup_vs_ransac_detect`` is the
    RANSAC peer's whole-volume fit vs echoguide's whole-volume detection on
    the same sweep volumes; ``speedup_vs_ransac_window`` the peer on
    echoguide's tracking window (the same box around the same previous pose)
    vs echoguide's windowed update on the same servo-tank frames;
    ``baseline_exhaustive`` the same for the thesis' grid search. Each side's
    median and volume count are in ``baseline_ransac`` / ``baseline_exhaustive``,
    what each baseline ran in ``baseline_config``.

    Parameters
    ----------
    quick : bool, optional
        Fewer trials, frames and seeds (smoke test).
    progress : callable(str), optional
        Told each phase as it starts.

    Returns
    -------
    dict
    """
    import functools

    import numba

    from echoguide.sim import BeatingHeartScene, InstrumentPlacement, ServoTankScene
    from echoguide.track import InstrumentModel

    _stage(progress, f"tank sweep, {len(_sweep_trials(quick)[2])} volumes")
    sweep, det = _tank_sweep(quick)

    # Update timing on a moving instrument (a robot-held anchor driver in the servo tank).
    base = np.array([0.0, 0.0, 42.0])

    def moving(t):
        return InstrumentPlacement(base + np.array([4 * np.sin(2.1 * t), 2 * np.sin(1.3 * t), 3 * np.sin(1.7 * t)]),
                                   np.array([-0.5, 0.05 * np.sin(t), -0.866]), 0.3 + 0.2 * t)

    servo = ServoTankScene(moving, seed=5)
    servo_model = InstrumentModel.from_instrument(servo.instrument)
    n_servo = 40 if quick else 250
    exhaustive_every = 10 if quick else 1
    exhaustive = functools.partial(_exhaustive_in_window, length_mm=servo_model.segment_length_mm)
    window_baselines = (("ransac", _ransac_in_window, 1), ("exhaustive", exhaustive, exhaustive_every))
    _stage(progress, f"servo-tank sequence, {n_servo} volumes with the RANSAC and grid-search baselines")
    servo_res, windowed = _tracking_sequence(servo, n_servo, servo_model, window_baselines)

    n_heart = 25 if quick else 250  # 10 s at 25 volumes/s
    heart_runs = {}
    seeds = (3,) if quick else (3, 1, 5, 8)
    for k, seed in enumerate(seeds):  # other seeds: other speckle, noise and rhythm
        _stage(progress, f"beating heart {k + 1}/{len(seeds)} (seed {seed}), {n_heart} volumes")
        heart = BeatingHeartScene(seed=seed, duration_s=15.0)
        heart_runs[seed], _ = _tracking_sequence(heart, n_heart, InstrumentModel.from_instrument(heart.instrument))
    heart_res = {"seed": 3, **heart_runs[3]}

    # Baselines, each on echoguide's volumes: whole-volume detection on the sweep, the window on the servo frames.
    ransac_detect = _paired_ms([r["echoguide"] for r in det], [r["ransac"] for r in det])
    points = [r["ransac_points"] for r in det if r["ransac_points"] is not None]
    ransac_detect["candidate_points_median"] = float(np.median(points)) if points else None
    ransac_detect["failures"] = len(det) - len(points)
    sub = [r for r in det if "exhaustive" in r]
    exhaustive_detect = _paired_ms([r["echoguide"] for r in sub], [r["exhaustive"] for r in sub])
    ransac_window = {**_window_comparison(windowed, "ransac"), **_ransac_window_quality(windowed)}
    exhaustive_window = _window_comparison(windowed, "exhaustive")
    _stage(progress, "physics validation set")
    physics = _physics_set(quick)
    threads = numba.get_num_threads()
    return {
        "benchmark": "track",
        "update_ms_median": servo_res["update_ms_median"],
        "update_ms_p99": servo_res["update_ms_p99"],
        "detect_ms_median": round(float(np.median([r["echoguide"] for r in det])), 2),
        "speedup_vs_ransac_detect": ransac_detect["speedup"],
        "speedup_vs_ransac_window": ransac_window["speedup"],
        "targets": {"update_ms_median": 5, "update_ms_p99": 10, "detect_ms_median": 150, "angle_rms_deg": 1.0,
                    "tip_rms_mm": 1.0, "marker_misidentifications": 0, "false_locks": 0},
        "thesis": {"gpu_detect_ms": 1700, "gpu_update_ms": 32, "cpu_detect_ms": 11700, "cpu_update_ms": 540,
                   "angle_rms_deg": 1.07, "tip_rms_mm_markers_found": 1.8, "tip_over_5mm_trials": 8},
        "baseline_exhaustive": {"detect": exhaustive_detect, "window": exhaustive_window},
        "baseline_ransac": {"detect": ransac_detect, "window": ransac_window},
        "baseline_config": _track_baseline_config(
            detect=ransac_detect, exhaustive_detect=exhaustive_detect, ransac_window=ransac_window,
            exhaustive_window=exhaustive_window, exhaustive_every=exhaustive_every,
            length_mm=servo_model.segment_length_mm, numba_threads=threads),
        "tank_sweep": sweep,
        "servo_tank_sequence": servo_res,
        "beating_heart_sequence": heart_res,
        "beating_heart_other_seeds": {str(k): {x: v[x] for x in ("tracked_frames", "lost_frames", "false_locks",
                                                                 "reinit_count", "angle_rms_deg", "tip_rms_mm")}
                                      for k, v in heart_runs.items() if k != 3},
        "physics_set": physics,
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "numba_threads": threads},
    }


BENCHMARKS["track"] = bench_track


def _target_sequence(scene, n_frames: int) -> tuple[dict, list[float]]:
    """Track instrument and X target together; target errors vs ground truth, confusions, timing."""
    from echoguide.sim import SimulatedSource
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    ttrack = TargetTracker()
    errs, times, statuses, confusions = [], [], [], 0
    for frame in SimulatedSource(scene, n_frames=n_frames):
        ipose = itrack.update(frame.volume)
        t0 = time.perf_counter()
        pose = ttrack.update(frame.volume, exclude=ipose)
        times.append(1e3 * (time.perf_counter() - t0))
        statuses.append(pose.status)
        if not pose.found:
            continue
        errs.append(float(np.linalg.norm(pose.position_mm - frame.truth.target_position_mm)))
        # a string lying along the true shaft is a confusion with the instrument
        d_true, tip = frame.truth.instrument_direction, frame.truth.instrument_tip_mm
        for d in (pose.direction1, pose.direction2):
            ang = math.degrees(math.acos(min(1.0, abs(float(np.dot(d, d_true))))))
            v = pose.position_mm - tip
            dist = float(np.linalg.norm(v - np.dot(v, d_true) * d_true))
            if ang < 15.0 and dist < 3.0:
                confusions += 1
    upd = [t for t, s in zip(times, statuses) if s == "tracking"]
    e = np.asarray(errs)
    return {"frames": n_frames, "tracked_frames": sum(s != "lost" for s in statuses),
            "rms_mm": round(float(np.sqrt(np.mean(e * e))), 3) if e.size else None,
            "max_mm": round(float(e.max()), 3) if e.size else None,
            "confusions_with_instrument": confusions, "reinit_count": ttrack.reinit_count,
            "update_ms_median": round(float(np.median(upd)), 3) if upd else None,
            "update_ms_p99": round(float(np.percentile(upd, 99)), 3) if upd else None}, upd


def _target_baseline_config() -> dict:
    """``bench target`` runs no baseline: it is compared with the thesis' published figures (its ``thesis``)."""
    return {"implementation": None, "measured_in_this_run": False,
            "compared_with": "the thesis' published figures (key 'thesis': 1.1 mm RMS, 1.7 mm max at 60 bpm, "
                             "30 ms per volume on a GeForce 8800 GTS), not re-run here",
            "volumes": None, "n_volumes": 0, "repetitions_per_volume": 0, "threads": None}


def bench_target(*, quick: bool = False, progress=None) -> dict:
    """X-target tracking on the servo tank (cam at 60 bpm, instrument present), and with the tip touching it.

    Parameters
    ----------
    quick : bool, optional
        40 frames per sequence instead of 250 (smoke test).
    progress : callable(str), optional
        Told each phase as it starts.

    Returns
    -------
    dict
        No baseline is run; ``baseline_config`` says so, and what the figures compare with.
    """
    import numba

    from echoguide.sim import InstrumentPlacement, ServoTankScene

    n = 40 if quick else 250  # 10 s at 25 volumes/s
    default = ServoTankScene(bpm=60.0, seed=6)
    _stage(progress, f"servo tank, {n} volumes")
    main, _ = _target_sequence(default, n)

    # The instrument follows the target with its tip on the crossing (1 mm above it, toward the probe).
    follow = ServoTankScene(bpm=60.0, seed=7)
    d = np.array([-0.5, 0.0, -0.866])

    def touching(t):
        return InstrumentPlacement(follow.target_at(t).center_mm + np.array([0.0, 0.0, -1.0]), d, 0.3)

    follow.instrument_pose = touching
    _stage(progress, f"servo tank with the tip touching the target, {n} volumes")
    touch, _ = _target_sequence(follow, n)
    return {
        "benchmark": "target",
        "scene": "servo-tank, cam 60 bpm, instrument present",
        "rms_mm": main["rms_mm"], "max_mm": main["max_mm"],
        "update_ms_median": main["update_ms_median"], "update_ms_p99": main["update_ms_p99"],
        "confusions_with_instrument": main["confusions_with_instrument"] + touch["confusions_with_instrument"],
        "frames_tracked": main["tracked_frames"], "frames_total": main["frames"],
        "targets": {"rms_mm": 0.5, "max_mm": 1.0, "update_ms_median": 5, "confusions_with_instrument": 0},
        "thesis": {"rms_mm": 1.1, "max_mm": 1.7, "compute_ms_gpu_8800gts": 30, "bpm": 60},
        "baseline_config": _target_baseline_config(),
        "servo_tank": main,
        "instrument_tip_touching_target": touch,
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "numba_threads": numba.get_num_threads()},
    }


BENCHMARKS["target"] = bench_target


def _pair_times_s(vols, cam, n: int, **kw) -> list[float]:
    """Seconds per :func:`~echoguide.render.render_stereo` pair, ``n`` renders cycling through ``vols``.

    Parameters
    ----------
    vols : sequence of echoguide.Volume
    cam : echoguide.render.Camera
    n : int
        Number of timed renders (render ``i`` uses ``vols[i % len(vols)]``).
    **kw
        Passed to ``render_stereo`` (transfer, early_termination, backend, ...).

    Returns
    -------
    list of float
    """
    from echoguide.render import render_stereo

    return _times_s(lambda i: render_stereo(vols[i % len(vols)], cam, **kw), n)


def _render_baseline_config(*, size: tuple[int, int], n_volumes: int, repetitions: int, threads: int,
                            early_termination: float, step_voxels: float) -> dict:
    """What ``bench render``'s numpy baseline (and the numba side of ``speedup_vs_numpy``) ran.

    Parameters
    ----------
    size : (int, int)
        Image size per eye both sides rendered for the ratio.
    n_volumes : int
        Volumes both sides rendered for the ratio.
    repetitions : int
        Timed numba renders per volume (the numpy reference renders each once).
    threads : int
        numba threads of the default-thread measurement.
    early_termination : float
        The opacity threshold both sides used (a ray stops once ``1 - o`` is at most this).
    step_voxels : float

    Returns
    -------
    dict
    """
    w, h = size
    return {"implementation": "echoguide.render.render_stereo(..., backend='numpy'): the plain-numpy reference "
                              "ray caster (raycast_reference: vectorised over rays, looping over samples)",
            "compared_with": "render_stereo(..., backend='numba'), same arguments, same camera, same volumes",
            "arguments": {"transfer": "ultrasound_transfer()", "step_voxels": step_voxels,
                          "early_termination": True, "early_termination_threshold": early_termination,
                          "empty_skip": False, "hit_opacity": 0.5, "viewing_distance_m": 0.5,
                          "eye_separation_mm": 63.0},
            "early_termination": {"baseline": early_termination, "echoguide": early_termination},
            "image_per_eye": [w, h],
            "camera": f"Camera.for_volume(volume, width=640, height=480).with_size({w}, {h})",
            "volumes": "BeatingHeartScene(seed=1) at t = 0.04 i s, i = 0..n_volumes-1 (both sides)",
            "n_volumes": int(n_volumes),
            "repetitions_per_volume": {"baseline": 1, "echoguide": int(repetitions)},
            "warm_up": "numba: one untimed render at this size first; numpy: none (nothing to compile)",
            "threads": {"baseline": "numpy: no explicit parallelism", "echoguide_numba": int(threads),
                        "echoguide_numba_1_thread": 1},
            "ratio": "speedup_vs_numpy = median numpy pair time / median numba pair time (per volume: the median "
                     "of its repetitions), same image size, volumes and early termination; "
                     "speedup_vs_numpy_1_thread: numba on 1 thread"}


def _backend_comparison(vols, cam, *, repetitions: int, **kw) -> dict:
    """The numpy reference vs numba (default threads and 1 thread) rendering the same pairs.

    Parameters
    ----------
    vols : sequence of echoguide.Volume
        Each rendered once by numpy and ``repetitions`` times by numba (after one untimed warm-up).
    cam : echoguide.render.Camera
    repetitions : int
    **kw
        ``render_stereo`` arguments shared by both sides (transfer, early termination, ...).

    Returns
    -------
    dict
        ``default_threads`` and ``one_thread``: :func:`_paired_ms` of numba (per volume, the
        median of its repetitions) vs numpy, over the same volumes.
    """
    import numba

    from echoguide.render import render_stereo

    ref_ms = [1e3 * t for t in _pair_times_s(vols, cam, len(vols), backend="numpy", **kw)]
    render_stereo(vols[0], cam, **kw)  # warm-up at this size
    threads = numba.get_num_threads()

    def per_volume_ms():
        ms = [1e3 * t for t in _pair_times_s(vols, cam, repetitions * len(vols), **kw)]
        return [float(np.median(ms[k::len(vols)])) for k in range(len(vols))]

    default = per_volume_ms()
    numba.set_num_threads(1)
    try:
        one = per_volume_ms()
    finally:
        numba.set_num_threads(threads)
    return {"default_threads": _paired_ms(default, ref_ms), "one_thread": _paired_ms(one, ref_ms)}


def bench_render(*, quick: bool = False, progress=None) -> dict:
    """Stereo ray casting at 640x480 per eye on the thesis beating-heart volume: numba vs the numpy reference.

    numba uses its default thread count for the 640x480 figures. The ratio to
    the numpy reference is measured with both backends on the same volumes,
    at the same image size (640x480; 160x120 with ``quick``) and with the same
    early ray termination (the default threshold,
    :data:`echoguide.render.DEFAULT_EARLY_TERMINATION`), numba at its default
    thread count and on one thread.

    Parameters
    ----------
    quick : bool, optional
        Few renders, the ratio at 160x120 on one volume (smoke test).
    progress : callable(str), optional
        Told each phase as it starts.

    Returns
    -------
    dict
    """
    import numba

    from echoguide.render import DEFAULT_EARLY_TERMINATION, Camera, render_stereo, ultrasound_transfer
    from echoguide.sim import BeatingHeartScene

    scene = BeatingHeartScene(seed=1)
    vols = [scene.simulate(0.04 * i, i).volume for i in range(4)]
    cam = Camera.for_volume(vols[0], width=640, height=480)
    tf = ultrasound_transfer()
    configs = {"plain": {}, "early_termination": {"early_termination": True},
               "early_termination+empty_skip": {"early_termination": True, "empty_skip": True}}
    n = 5 if quick else 30
    out = {}
    for name, kw in configs.items():
        _stage(progress, f"numba, {name.replace('_', ' ')}, {n} pairs")
        render_stereo(vols[0], cam, transfer=tf, **kw)  # warm-up: compile / cache load
        times = _pair_times_s(vols, cam, n, transfer=tf, **kw)
        med = float(np.median(times))
        out[name] = {"pairs_per_s": round(1.0 / med, 2), "ms_median": round(1e3 * med, 2),
                     "ms_p90": round(1e3 * float(np.percentile(times, 90)), 2), "pairs": n}

    # Like for like: both backends at one image size, on the same volumes, with the same early termination.
    size = (160, 120) if quick else (640, 480)
    ref_vols = vols[:1 if quick else 2]
    reps = 5 if quick else 3
    threads = numba.get_num_threads()
    _stage(progress, f"numba vs the numpy reference at {size[0]} x {size[1]}")
    cmp = _backend_comparison(ref_vols, cam.with_size(*size), repetitions=reps, transfer=tf, early_termination=True)
    ratio, ratio_1t = cmp["default_threads"], cmp["one_thread"]
    scale = (640 * 480) / (size[0] * size[1])
    headline = out["early_termination"]
    return {
        "benchmark": "render",
        "stereo_fps": headline["pairs_per_s"],
        "config": "early_termination (<= 0.5/255 change), step 1 voxel, ultrasound_transfer()",
        "image_per_eye": [640, 480],
        "shape_xyz": list(vols[0].shape_xyz),
        "target_stereo_fps": 10.0,
        "thesis": {"stereo_fps": 70, "gpus": "2x 7800GT", "resolution": [640, 480]},
        "numba_threads": int(threads),
        "numba": out,
        "baseline_numpy_reference": {"image_per_eye": list(size), "n_volumes": ratio["baseline_n_volumes"],
                                     "ms_median": ratio["baseline_ms_median"],
                                     "numba_n_volumes": ratio["echoguide_n_volumes"],
                                     "numba_ms_median": ratio["echoguide_ms_median"],
                                     "numba_1_thread_ms_median": ratio_1t["echoguide_ms_median"],
                                     "stereo_fps_640x480_equiv": _sig(1e3 / (ratio["baseline_ms_median"] * scale)),
                                     "640x480_equiv_scaled_by": scale},
        "speedup_vs_numpy": ratio["speedup"],
        "speedup_vs_numpy_1_thread": ratio_1t["speedup"],
        "baseline_config": _render_baseline_config(size=size, n_volumes=len(ref_vols), repetitions=reps,
                                                   threads=threads, early_termination=DEFAULT_EARLY_TERMINATION,
                                                   step_voxels=1.0),
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numba": numba.__version__},
    }


BENCHMARKS["render"] = bench_render

from echoguide.stream_bench import bench_stream  # noqa: E402


def _bench_stream(*, quick: bool = False, progress=None) -> dict:
    """:func:`echoguide.stream_bench.bench_stream`, its phases named once (it reports none itself)."""
    _stage(progress, "sustained 25 Hz for 1 s, maximum rate 1 s, fuzzing 2000 messages" if quick else
           "sustained 25 Hz for 60 s, then maximum rate for 5 s, then fuzzing 100000 messages")
    return bench_stream(quick=quick)


BENCHMARKS["stream"] = _bench_stream
