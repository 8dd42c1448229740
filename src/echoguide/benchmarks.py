"""Benchmarks behind ``echoguide bench NAME --json``; each returns one JSON-able dict.

Every benchmark measures its baseline in the same run (here the plain-numpy
reference backend of the same simulator), so ratios survive a noisy machine.
Timings are wall-clock medians; numba compilation is excluded by a warm-up.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

__all__ = ["BENCHMARKS", "bench_sim", "bench_track", "bench_target", "bench_render", "physics_set_folder"]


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


def _angle_tip_errors(direction, tip, truth) -> tuple[float, float]:
    import math

    from echoguide import geometry

    ang = math.degrees(float(geometry.line_angle_rad(direction, truth.instrument_direction)))
    return ang, float(np.linalg.norm(np.asarray(tip) - truth.instrument_tip_mm))


def _rms(values) -> float | None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return round(float(np.sqrt(np.mean(v * v))), 3) if v.size else None


def _tank_sweep(quick: bool) -> dict:
    """Fig. 3.5 protocol for tape-coated steel and the marker anchor driver; tracker vs RANSAC peer."""
    from echoguide.sim import Instrument, TankScene, tank_protocol
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.ransac import ransac_line

    phis = (0, 30, 60) if quick else (0, 10, 20, 30, 40, 50, 60)
    n_pos = 2 if quick else 5
    out = {}
    detect_ms = []
    ransac_ms = []
    for name, inst in (("tape_steel", Instrument(diameter_mm=5.2, material="tape_steel")),
                       ("anchor_driver", Instrument.anchor_driver())):
        model = InstrumentModel.from_instrument(inst)
        angs, tips, r_angs, r_tips, lost, misid = [], [], [], [], 0, 0
        for trial in tank_protocol(phis_deg=phis, n_positions=n_pos):
            sim = TankScene(inst, trial.pose, seed=100 + trial.position_index).simulate(0.0)
            t0 = time.perf_counter()
            pose = InstrumentTracker(model).detect(sim.volume)
            detect_ms.append(1e3 * (time.perf_counter() - t0))
            if pose.found:
                a, t = _angle_tip_errors(pose.direction, pose.tip_mm, sim.truth)
                angs.append(a)
                tips.append(t)
                if pose.markers is not None and sim.truth.instrument_markers_mm is not None:
                    if np.max(np.linalg.norm(pose.markers - sim.truth.instrument_markers_mm, axis=1)) > 1.5:
                        misid += 1
            else:
                lost += 1
            t0 = time.perf_counter()
            r = ransac_line(sim.volume, seed=0)
            ransac_ms.append(1e3 * (time.perf_counter() - t0))
            if r is not None:
                a, t = _angle_tip_errors(r.direction, r.tip_mm, sim.truth)
                r_angs.append(a)
                r_tips.append(t)
        out[name] = {"trials": len(angs) + lost, "lost": lost, "angle_rms_deg": _rms(angs),
                     "angle_max_deg": round(max(angs), 3) if angs else None, "tip_rms_mm": _rms(tips),
                     "tip_max_mm": round(max(tips), 3) if tips else None,
                     "marker_misidentifications": misid if inst.markers is not None else None,
                     "ransac_angle_rms_deg": _rms(r_angs), "ransac_tip_rms_mm": _rms(r_tips),
                     "ransac_failures": len(angs) + lost - len(r_angs)}
    out["phis_deg"] = list(phis)
    out["positions"] = n_pos
    return out, detect_ms, ransac_ms


def _tracking_sequence(scene, n_frames: int, model) -> dict:
    """Track a sequence with update(); errors against ground truth, timing, locks and re-inits."""
    from echoguide.sim import SimulatedSource
    from echoguide.track import InstrumentTracker

    tracker = InstrumentTracker(model)
    times, angs, tips, statuses, false_locks = [], [], [], [], 0
    for frame in SimulatedSource(scene, n_frames=n_frames):
        t0 = time.perf_counter()
        pose = tracker.update(frame.volume)
        times.append(1e3 * (time.perf_counter() - t0))
        statuses.append(pose.status)
        if pose.found:
            a, t = _angle_tip_errors(pose.direction, pose.tip_mm, frame.truth)
            angs.append(a)
            tips.append(t)
            if a > 10.0 or t > 10.0:
                false_locks += 1  # a pose far from the instrument: locked onto something else
    upd = [t for t, s in zip(times, statuses) if s == "tracking"]
    return {"frames": n_frames, "tracked_frames": sum(s != "lost" for s in statuses),
            "lost_frames": statuses.count("lost"), "false_locks": false_locks, "reinit_count": tracker.reinit_count,
            "angle_rms_deg": _rms(angs), "tip_rms_mm": _rms(tips),
            "update_ms_median": round(float(np.median(upd)), 3) if upd else None,
            "update_ms_p99": round(float(np.percentile(upd, 99)), 3) if upd else None}, upd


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


def bench_track(*, quick: bool = False) -> dict:
    """Instrument tracking: speed (tracker vs the thesis' exhaustive search vs RANSAC) and accuracy.

    Tank sweep (Fig. 3.5 protocol) for tape-coated steel and the marker anchor
    driver, a servo-tank sequence with the instrument moving (update timing),
    a beating-heart sequence (robustness: false locks, re-initialisations),
    and ``physics_set``: accuracy on the independent physics validation set
    (volumes not made by echoguide's simulator; :func:`_physics_set`).
    """
    import numba

    from echoguide.sim import BeatingHeartScene, Instrument, InstrumentPlacement, ServoTankScene, TankScene
    from echoguide.sim import tank_protocol
    from echoguide.track import InstrumentModel
    from echoguide.track.radon import RadonSampler
    from echoguide.track.search import exhaustive_grid_search

    sweep, detect_ms, ransac_ms = _tank_sweep(quick)

    # Update timing on a moving instrument (a robot-held anchor driver in the servo tank).
    base = np.array([0.0, 0.0, 42.0])

    def moving(t):
        return InstrumentPlacement(base + np.array([4 * np.sin(2.1 * t), 2 * np.sin(1.3 * t), 3 * np.sin(1.7 * t)]),
                                   np.array([-0.5, 0.05 * np.sin(t), -0.866]), 0.3 + 0.2 * t)

    servo = ServoTankScene(moving, seed=5)
    n_servo = 40 if quick else 250
    servo_res, upd = _tracking_sequence(servo, n_servo, InstrumentModel.from_instrument(servo.instrument))

    n_heart = 25 if quick else 250  # 10 s at 25 volumes/s
    heart_runs = {}
    for seed in ((3,) if quick else (3, 1, 5, 8)):  # other seeds: other speckle, noise and rhythm
        heart = BeatingHeartScene(seed=seed, duration_s=15.0)
        heart_runs[seed], _ = _tracking_sequence(heart, n_heart, InstrumentModel.from_instrument(heart.instrument))
    heart_res = {"seed": 3, **heart_runs[3]}

    # Baselines measured in this run: the thesis' plain grid search (detection and tracking window).
    inst = Instrument(diameter_mm=5.2, material="tape_steel")
    trial = tank_protocol(phis_deg=(30,), n_positions=1)[0]
    vol = TankScene(inst, trial.pose, seed=9).simulate(0.0).volume
    sampler = RadonSampler(vol)
    exhaustive_grid_search(RadonSampler(vol), 30.0, spatial_step_voxels=20)  # compile outside the timing
    t0 = time.perf_counter()
    found = exhaustive_grid_search(sampler, 30.0)
    exh_detect_ms = 1e3 * (time.perf_counter() - t0)
    ex_times = []
    for _ in range(2 if quick else 5):
        t0 = time.perf_counter()
        exhaustive_grid_search(sampler, 30.0, spatial_step_voxels=1, angular_step_deg=2.0, center_mm=found.center_mm,
                               window_voxels=5, window_deg=10.0, direction=found.direction)
        ex_times.append(1e3 * (time.perf_counter() - t0))
    exh_update_ms = float(np.median(ex_times))
    physics = _physics_set(quick)
    det_med = float(np.median(detect_ms))
    upd_med = servo_res["update_ms_median"]
    return {
        "benchmark": "track",
        "update_ms_median": upd_med,
        "update_ms_p99": servo_res["update_ms_p99"],
        "detect_ms_median": round(det_med, 2),
        "targets": {"update_ms_median": 5, "update_ms_p99": 10, "detect_ms_median": 150, "angle_rms_deg": 1.0,
                    "tip_rms_mm": 1.0, "marker_misidentifications": 0, "false_locks": 0},
        "thesis": {"gpu_detect_ms": 1700, "gpu_update_ms": 32, "cpu_detect_ms": 11700, "cpu_update_ms": 540,
                   "angle_rms_deg": 1.07, "tip_rms_mm_markers_found": 1.8, "tip_over_5mm_trials": 8},
        "baseline_exhaustive": {"detect_ms": round(exh_detect_ms, 1), "update_ms_median": round(exh_update_ms, 1),
                                "detect_speedup": round(exh_detect_ms / det_med, 1),
                                "update_speedup": round(exh_update_ms / upd_med, 1) if upd_med else None},
        "baseline_ransac": {"ms_median": round(float(np.median(ransac_ms)), 2),
                            "speedup_vs_ransac": round(float(np.median(ransac_ms)) / upd_med, 1) if upd_med else None},
        "tank_sweep": sweep,
        "servo_tank_sequence": servo_res,
        "beating_heart_sequence": heart_res,
        "beating_heart_other_seeds": {str(k): {x: v[x] for x in ("tracked_frames", "lost_frames", "false_locks",
                                                                 "reinit_count", "angle_rms_deg", "tip_rms_mm")}
                                      for k, v in heart_runs.items() if k != 3},
        "physics_set": physics,
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "numba_threads": numba.get_num_threads()},
    }


BENCHMARKS["track"] = bench_track


def _target_sequence(scene, n_frames: int) -> tuple[dict, list[float]]:
    """Track instrument and X target together; target errors vs ground truth, confusions, timing."""
    import math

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


def bench_target(*, quick: bool = False) -> dict:
    """X-target tracking on the servo tank (cam at 60 bpm, instrument present), and with the tip touching it."""
    import numba

    from echoguide.sim import InstrumentPlacement, ServoTankScene

    n = 40 if quick else 250  # 10 s at 25 volumes/s
    default = ServoTankScene(bpm=60.0, seed=6)
    main, _ = _target_sequence(default, n)

    # The instrument follows the target with its tip on the crossing (1 mm above it, toward the probe).
    follow = ServoTankScene(bpm=60.0, seed=7)
    d = np.array([-0.5, 0.0, -0.866])

    def touching(t):
        return InstrumentPlacement(follow.target_at(t).center_mm + np.array([0.0, 0.0, -1.0]), d, 0.3)

    follow.instrument_pose = touching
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
        "servo_tank": main,
        "instrument_tip_touching_target": touch,
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "numba_threads": numba.get_num_threads()},
    }


BENCHMARKS["target"] = bench_target


def bench_render(*, quick: bool = False) -> dict:
    """Stereo ray casting at 640x480 per eye on the thesis beating-heart volume: numba vs the numpy reference.

    numba uses its default thread count. The numpy reference renders a 160x120 pair; its time is scaled by
    the pixel ratio (x16) to a 640x480-equivalent rate.
    """
    import numba

    from echoguide.render import Camera, render_stereo, ultrasound_transfer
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
        render_stereo(vols[0], cam, transfer=tf, **kw)  # warm-up: compile / cache load
        times = _median_time_s(lambda i: render_stereo(vols[i % len(vols)], cam, transfer=tf, **kw), n)
        med = float(np.median(times))
        out[name] = {"pairs_per_s": round(1.0 / med, 2), "ms_median": round(1e3 * med, 2),
                     "ms_p90": round(1e3 * float(np.percentile(times, 90)), 2), "pairs": n}
    small = cam.with_size(160, 120)
    ref_times = _median_time_s(lambda i: render_stereo(vols[0], small, transfer=tf, backend="numpy"),
                               1 if quick else 2)
    nb_small = _median_time_s(lambda i: render_stereo(vols[0], small, transfer=tf), 5)
    ref_med = float(np.median(ref_times)) * (640 * 480) / (160 * 120)
    headline = out["early_termination"]
    return {
        "benchmark": "render",
        "stereo_fps": headline["pairs_per_s"],
        "config": "early_termination (<= 0.5/255 change), step 1 voxel, ultrasound_transfer()",
        "image_per_eye": [640, 480],
        "shape_xyz": list(vols[0].shape_xyz),
        "target_stereo_fps": 10.0,
        "thesis": {"stereo_fps": 70, "gpus": "2x 7800GT", "resolution": [640, 480]},
        "numba_threads": int(numba.get_num_threads()),
        "numba": out,
        "baseline_numpy_reference": {"stereo_fps_640x480_equiv": round(1.0 / ref_med, 3),
                                     "ms_median_160x120": round(1e3 * float(np.median(ref_times)), 1),
                                     "numba_ms_median_160x120": round(1e3 * float(np.median(nb_small)), 2)},
        "speedup_vs_numpy": round(headline["pairs_per_s"] * ref_med, 1),
        "quick": bool(quick),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numba": numba.__version__},
    }


BENCHMARKS["render"] = bench_render

from echoguide.stream.bench import bench_stream  # noqa: E402

BENCHMARKS["stream"] = bench_stream
