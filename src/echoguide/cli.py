"""The ``echoguide`` command: demo, simulate, experiment, render, validate, bench, serve, record.

Every argument is checked before a command starts its work (:mod:`echoguide._cli_args`): a bad
one exits with status 2 and one line in the user's terms. Ctrl-C (SIGINT) and SIGTERM stop every
command with one line and exit status 130 / 143, after the same clean-up (child processes stopped,
shared memory freed); the live ``demo``, ``serve`` and ``record`` still print and write what they
have.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import logging
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path

from echoguide import _cli_args as cli_args
from echoguide._cli_args import UsageError

logger = logging.getLogger(__name__)

__all__ = ["main", "Interrupted"]

# canonical scene names per command (echoguide._cli_args.SCENE_NAMES); the demo's old "heart" and "tank"
# (the chapter 4 servo tank: the demo has no chapter 3 tank) still work
_DEMO_SCENES = ("beating-heart", "servo-tank")
_DEMO_SCENE_ALIASES = {"heart": "beating-heart", "tank": "servo-tank"}
_OFFLINE_FILES = ("demo.seq.nrrd", "demo.seq.json", "demo-preview.png", "demo-tracking.json")


def _scene_kwargs(args) -> dict:
    from echoguide.sim import probe_preset
    from echoguide.sim.probe import ProbeGeometry

    probe = probe_preset(args.probe)
    if args.pyramidal and not probe.pyramidal:
        probe = ProbeGeometry(probe.shape_xyz, probe.extent_mm, pyramidal=True, rate_hz=probe.rate_hz)
    kw = {"probe": probe, "seed": args.seed}
    if args.scene in ("beating-heart", "servo-tank"):
        kw["bpm"] = args.bpm
    if args.scene == "beating-heart":
        kw["variability"] = args.variability
        kw["duration_s"] = args.frames / probe.rate_hz + 5.0
    return kw


def simulate_to_file(scene, n_frames: int, out: Path, *, preview: bool, progress: bool = True,
                     metadata: dict | None = None) -> dict:
    """Simulate ``n_frames`` volumes of ``scene`` into ``out`` (.seq.nrrd + .seq.json [+ preview PNG])."""
    from tqdm import tqdm

    from echoguide import io
    from echoguide.sim import SimulatedSource

    volumes, truths = [], []
    t0 = time.perf_counter()
    source = SimulatedSource(scene, n_frames=n_frames)
    for frame in tqdm(source, total=n_frames, desc=f"simulating {scene.name}", unit="vol",
                      disable=not progress, file=sys.stderr):
        volumes.append(frame.volume)
        truths.append(frame.truth.to_dict())
    elapsed = time.perf_counter() - t0
    meta = {"scene": scene.name, "seed": scene.seed, "probe": _probe_dict(scene.probe),
            "rate_hz": scene.probe.rate_hz, **(metadata or {})}
    out.parent.mkdir(parents=True, exist_ok=True)  # only now: an interrupted run leaves no empty folder
    io.write_sequence(out, volumes, frames=truths, metadata=meta)
    result = {"recording": str(out), "sidecar": str(io.sidecar_path(out)), "frames": n_frames,
              "shape_xyz": list(scene.probe.shape_xyz), "simulate_s": round(elapsed, 3)}
    if preview:
        result["preview"] = str(write_preview(out, volumes, truths, scene.name))
    return result


def _probe_dict(probe) -> dict:
    return {"shape_xyz": list(probe.shape_xyz), "extent_mm": list(probe.extent_mm), "pyramidal": probe.pyramidal}


def write_preview(out: Path, volumes, truths, title: str) -> Path:
    """Montage (slices + MIPs) of the first and middle frames, next to ``out``."""
    import numpy as np

    from echoguide.preview import montage, save_montage_grid

    picks = sorted({0, len(volumes) // 2})
    images = []
    for n in picks:
        tr = truths[n]
        marks = [np.asarray(tr[k]) for k in ("instrument_tip_mm", "target_position_mm") if tr.get(k) is not None]
        point = marks[0] if marks else None
        images.append(montage(volumes[n], point_mm=point, marks_mm=marks,
                              title=f"{title}  frame {n}  t={volumes[n].timestamp_s:.2f}s  "
                                    "(red: instrument tip, green: target)"))
    path = out.with_name(out.name[: -len(".seq.nrrd")] + "-preview.png")
    save_montage_grid(path, images, columns=1)
    return path


def _instrument(name: str | None, material: str | None):
    from echoguide.sim import Instrument

    if name == "anchor-driver":
        inst = Instrument.anchor_driver()
    elif name == "servo-anchor-driver":
        inst = Instrument.servo_anchor_driver()
    elif name == "rod" or (name is None and material is not None):
        inst = Instrument()
    else:
        return None
    if material is not None:
        inst = dataclasses.replace(inst, material=material)
    return inst


def _cmd_simulate(args) -> int:
    from echoguide import io

    cli_args.check_new_file("--out", args.out, args.force)
    cli_args.check_new_file("--out", io.sidecar_path(args.out), args.force)  # its ground truth beside it

    from echoguide.sim import TankScene, make_scene

    kw = _scene_kwargs(args)
    inst = _instrument(args.instrument, args.material)
    if inst is not None:
        kw["instrument"] = inst
    if args.scene == "tank":
        scene = TankScene.protocol_sweep(**kw)  # one Fig. 3.5 stage position per volume
    else:
        scene = make_scene(args.scene, **kw)
    result = simulate_to_file(scene, args.frames, args.out, preview=args.preview, progress=not args.quiet)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['frames']} volumes to {result['recording']} (ground truth: {result['sidecar']})")
        if "preview" in result:
            print(f"preview: {result['preview']}")
    return 0


def _robot_spec(text: str) -> str:
    from echoguide.stream.robot_bridge import parse_robot_spec

    try:
        parse_robot_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _ekg_spec(text: str) -> str:
    if not text.startswith("lsl://") or not text[6:].strip():
        raise argparse.ArgumentTypeError(f"must be lsl://STREAM_NAME, got {text}")
    return text


def _vector3(text: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"must be three numbers X,Y,Z (mm), got {text}")
    return v


def _cmd_demo(args) -> int:
    if args.instrument is not None and args.source is None:
        _check_drawable(args.instrument)  # before the kernels compile
    outside = [o for o, v in (("--robot", args.robot), ("--ekg", args.ekg), ("--port-calibration",
                                                                           args.port_calibration)) if v is not None]
    if outside and (args.offline or args.source is None or args.robot is None or args.port_calibration is None):
        raise UsageError(f"{', '.join(outside)}: the outside-device loop needs --source, --robot and "
                         "--port-calibration together (and no --offline)")
    if args.offline:
        live = [o for o, v in (("--source", args.source), ("--report", args.report), ("--duration", args.duration))
                if v is not None]
        if live:
            raise UsageError(f"{', '.join(live)}: not with --offline (the recording demo)")
        return _offline_demo(args)
    if args.report is not None:
        cli_args.check_out_dir("--report", args.report, args.force)
        _note_new_dir(args.report)
    if not args.headless and args.port != 0:
        cli_args.check_listen_address(args.host, args.port)  # before the kernels compile
    from echoguide.demo import run_demo
    from echoguide.devices.robot import RobotLinkError
    from echoguide.runtime.scanner_process import ScannerProcessError
    from echoguide.runtime.tracker_process import TrackerProcessError

    try:
        m = run_demo(scene=args.scene, source=args.source, host=args.host, port=args.port, bpm=args.bpm,
                     seed=args.seed, predictor=args.predictor, imaging_delay_s=args.imaging_delay_ms / 1e3,
                     duration_s=args.duration, headless=args.headless, report_dir=args.report,
                     print_metrics=not args.quiet, out=sys.stderr if args.json else None,
                     tracker_process=args.trackers == "process",
                     simulator_process=args.simulator == "process", instrument=args.instrument,
                     status=None if args.quiet else _status_line("demo"),
                     warn=_status_line("demo", "warning: "),  # also with --quiet: the run is not what it should be
                     robot=args.robot, ekg=args.ekg, port_calibration=args.port_calibration,
                     tip_offset_mm=args.tip_offset_mm)
    except (ValueError, OSError, TrackerProcessError, ScannerProcessError, RobotLinkError) as exc:
        print(f"echoguide demo: {exc}", file=sys.stderr)
        return 2
    if args.report and not args.json:
        print(f"echoguide demo: report at {Path(m['report']).resolve()}")
    if args.json:
        print(json.dumps(m, allow_nan=False, default=_json_default))
    return 0


def _check_drawable(description) -> None:
    """Refuse (:class:`UsageError`) an ``--instrument`` that the built-in simulator cannot draw."""
    from echoguide.demo import drawn_instrument

    try:
        drawn_instrument(description)
    except ValueError as exc:
        raise UsageError(f"--instrument {description.name}: the simulator cannot draw it ({exc})") from None


def _out_dir(args, name: str, *, files=None) -> Path:
    """``--out`` (refused if it holds files, or ``files``, unless ``--force``), else a free default folder."""
    if args.out is not None:
        cli_args.check_out_dir("--out", args.out, args.force, files=files)
        return _note_new_dir(args.out)
    out = cli_args.default_out_dir(name, files=files)
    cli_args.check_out_dir(f"the default output folder (--out {out})", out, True)  # writable
    return _note_new_dir(out)


_NEW_DIRS: list[Path] = []
"""Output folders this command is about to create: removed again if it stops early and they stayed empty."""


def _note_new_dir(path: Path) -> Path:
    if not path.exists():
        _NEW_DIRS.append(path)
    return path


def _remove_empty_new_dirs() -> None:
    while _NEW_DIRS:
        path = _NEW_DIRS.pop()
        try:
            path.rmdir()  # only an empty folder; anything written in it stays
        except OSError:
            pass


def _status_line(command: str, prefix: str = ""):
    """A one-line status printer on stderr (connecting, waiting, compiling, warnings), for long silent waits."""
    def status(text: str) -> None:
        print(f"echoguide {command}: {prefix}{text}", file=sys.stderr, flush=True)
    return status


def _offline_demo(args) -> int:
    from echoguide.sim import BeatingHeartScene

    out_dir = _out_dir(args, "demo", files=_OFFLINE_FILES)
    n = max(1, int(round(args.seconds * 25)))
    scene = BeatingHeartScene(seed=args.seed, bpm=args.bpm, duration_s=args.seconds + 5.0)
    if args.instrument is not None:
        from echoguide.demo import drawn_instrument

        scene.instrument = drawn_instrument(args.instrument, scene.instrument)
    print(f"echoguide demo: simulating {args.seconds:g} s of a beating heart at {args.bpm:g} bpm "
          f"({n} volumes of {'x'.join(map(str, scene.probe.shape_xyz))} voxels)")
    result = simulate_to_file(scene, n, out_dir / "demo.seq.nrrd", preview=True, progress=not args.quiet)
    print(f"  recording : {Path(result['recording']).resolve()}  (open in 3D Slicer: File > Add Data)")
    print(f"  truth     : {Path(result['sidecar']).resolve()}")
    print(f"  preview   : {Path(result['preview']).resolve()}")
    print(f"  simulated in {result['simulate_s']:.2f} s ({n / max(result['simulate_s'], 1e-9):.0f} volumes/s)")
    summary = track_recording(Path(result["recording"]), out_dir / "demo-tracking.json", instrument=args.instrument,
                              progress=not args.quiet)
    print(f"  tracking  : instrument in {summary['instrument']['tracked']}/{n} volumes "
          f"(axis RMS {summary['instrument']['angle_rms_deg']} deg, tip RMS {summary['instrument']['tip_rms_mm']} mm), "
          f"target in {summary['target']['tracked']}/{n} (RMS {summary['target']['rms_mm']} mm), "
          f"{summary['ms_per_volume']} ms per volume")
    print(f"  poses     : {(out_dir / 'demo-tracking.json').resolve()}")
    return 0


def track_recording(recording: Path, out_json: Path, instrument=None, *, progress: bool = False) -> dict:
    """Run the instrument and target trackers over a recording; write per-frame poses and a summary.

    ``instrument``: the instrument description tracked (default: the shipped anchor driver);
    ``progress``: a progress bar over the volumes on stderr.
    """
    import math

    import numpy as np

    from echoguide import geometry, io
    from echoguide._progress import Progress
    from echoguide.instruments import load_instrument
    from echoguide.track import InstrumentModel, InstrumentTracker, TargetTracker

    rec = io.read_sequence(recording)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(load_instrument("anchor-driver") if instrument is None
                                                               else instrument))
    ttrack = TargetTracker()
    frames, angs, tips, terrs = [], [], [], []
    t0 = time.perf_counter()
    with Progress("tracking", total=len(rec.volumes), unit="vol", enabled=progress) as bar:
        for n, vol in enumerate(rec.volumes):
            ip = itrack.update(vol)
            tp = ttrack.update(vol, exclude=ip)
            truth = rec.frames[n] if rec.frames else {}
            entry = {"t_s": vol.timestamp_s, "instrument_status": ip.status, "target_status": tp.status,
                     "instrument_tip_mm": None if ip.tip_mm is None else ip.tip_mm.tolist(),
                     "instrument_direction": None if ip.direction is None else ip.direction.tolist(),
                     "target_position_mm": None if tp.position_mm is None else tp.position_mm.tolist()}
            if ip.found and truth.get("instrument_tip_mm") is not None:
                angs.append(math.degrees(geometry.line_angle_rad(ip.direction,
                                                                 np.asarray(truth["instrument_direction"]))))
                tips.append(float(np.linalg.norm(ip.tip_mm - np.asarray(truth["instrument_tip_mm"]))))
            if tp.found and truth.get("target_position_mm") is not None:
                terrs.append(float(np.linalg.norm(tp.position_mm - np.asarray(truth["target_position_mm"]))))
            frames.append(entry)
            bar.update(1)
    elapsed = time.perf_counter() - t0

    def rms(v):
        return round(float(np.sqrt(np.mean(np.square(v)))), 2) if v else None

    summary = {"instrument": {"tracked": sum(f["instrument_status"] != "lost" for f in frames),
                              "angle_rms_deg": rms(angs), "tip_rms_mm": rms(tips)},
               "target": {"tracked": sum(f["target_status"] != "lost" for f in frames), "rms_mm": rms(terrs)},
               "ms_per_volume": round(1e3 * elapsed / max(len(frames), 1), 1)}
    io.write_json_atomic(out_json, {"summary": summary, "frames": frames})
    return summary


def _cmd_render(args) -> int:
    from PIL import Image
    from tqdm import tqdm

    from echoguide import io
    from echoguide.render import (Camera, Overlays, compose, draw_overlays, render, render_stereo, to_rgb,
                                  ultrasound_transfer)

    out = Path(args.out)
    cli_args.check_out_dir("--out", out, args.force)
    _note_new_dir(out)
    rec = io.read_sequence(args.file)
    frames = None
    if args.overlays is not None:
        doc = json.loads(Path(args.overlays).read_text(encoding="utf-8"))
        frames = doc.get("frames") if isinstance(doc, dict) else doc
        if not isinstance(frames, list) or len(frames) != len(rec.volumes):
            raise UsageError(f"--overlays {args.overlays}: expected a list of {len(rec.volumes)} frames (or a "
                             f"sidecar with 'frames'), got {type(frames).__name__} of length "
                             f"{len(frames) if isinstance(frames, list) else 0}")
    out.mkdir(parents=True, exist_ok=True)
    cam = Camera.for_volume(rec.volumes[0], width=args.width, height=args.height,
                            azimuth_deg=args.azimuth, elevation_deg=args.elevation)
    kw = {"transfer": ultrasound_transfer(), "early_termination": True, "step_voxels": args.step}
    video = None
    for n, vol in enumerate(tqdm(rec.volumes, desc=f"rendering {args.stereo}", unit="frame",
                                 disable=args.quiet, file=sys.stderr)):
        if args.stereo == "mono":
            views = [render(vol, cam, **kw)]
        else:
            pair = render_stereo(vol, cam, **kw)
            views = [pair.left, pair.right]
        rgbs = [to_rgb(v) for v in views]
        if frames is not None:
            ov = Overlays.from_truth(frames[n])
            rgbs = [draw_overlays(rgb, v.camera, ov, rendering=v) for rgb, v in zip(rgbs, views)]
        frame = compose(args.stereo, *rgbs)
        Image.fromarray(frame).save(out / f"frame_{n:05d}.png")
        if n == 0:
            video = _open_video(out / "frames.mp4", fps=rec.metadata.get("rate_hz", 25.0)) if args.mp4 else None
        if video is not None:
            video.append_data(frame)
    print(f"wrote {len(rec.volumes)} {args.stereo} frames to {out.resolve()}")
    if video is not None:
        video.close()
        print(f"video: {(out / 'frames.mp4').resolve()}")
    return 0


def _open_video(path: Path, *, fps: float):
    """An MP4 writer if imageio with its ffmpeg plugin is installed (``pip install imageio imageio-ffmpeg``)."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the encoder imageio uses for MP4)
    except ImportError:
        print("no MP4 written: install imageio and imageio-ffmpeg for video output", file=sys.stderr)
        return None
    return imageio.get_writer(str(path), fps=float(fps), codec="libx264", macro_block_size=1)


def _cmd_bench(args) -> int:
    from echoguide.benchmarks import BENCHMARKS

    from echoguide._progress import Progress

    fn = BENCHMARKS[args.name]
    expected = "--quick: a few seconds" if args.quick else _BENCH_TIME.get(args.name)
    with Progress(f"bench {args.name}", expected=expected, enabled=not args.quiet) as progress:
        result = fn(quick=args.quick, progress=progress.stage)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def _cmd_validate(args) -> int:
    from echoguide import io
    from echoguide.validation import evaluate, load_labelled_folder, summarize_by_field_of_view
    from echoguide.validation.report import markdown_table, write_montages

    out = _out_dir(args, "validate")
    volumes = load_labelled_folder(args.folder)
    results = evaluate(volumes, ransac=not args.no_ransac, progress=not args.quiet, gate=args.gate,
                       instrument=args.instrument)
    summary = summarize_by_field_of_view(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "validate.md").write_text(markdown_table(results, summary), encoding="utf-8")
    pages = [] if args.no_montages else write_montages(out, volumes, results)
    doc = {"folder": str(args.folder), "gate": args.gate,
           "instrument": None if args.instrument is None else args.instrument.to_dict(), "summary": summary, "volumes": [r.to_dict() for r in results],
           "table": str(out / "validate.md"), "montages": [str(p) for p in pages]}
    io.write_json_atomic(out / "validate.json", doc)
    if args.json:
        print(json.dumps({k: doc[k] for k in ("folder", "gate", "summary", "table", "montages")}))
    else:
        for r in results:
            e = r.instrument
            state = ("found" if r.instrument_found else "MISSED") if r.has_instrument else (
                "FALSE POSE" if r.instrument_found else "no instrument, none found")
            err = (f"angle {e.angle_deg:5.2f} deg  offset {e.axis_offset_mm:4.2f} mm  tip {e.tip_mm:5.2f} mm "
                   f"({r.tip_source})" if e else "")
            tgt = "" if not (r.has_target or r.target_found) else (
                f"  target {'%.2f mm' % r.target_mm if r.target_mm is not None else ('FALSE POSE' if not r.has_target else 'missed')}")
            print(f"{r.name:36s} {r.field_of_view:8s} {state:10s} {err}{tgt}")
        for kind, s in summary.items():
            print(f"[{kind}] detected {s['detected_fraction']}  angle rms/max {s['angle_rms_deg']}/{s['angle_max_deg']} deg"
                  f"  offset max {s['axis_offset_max_mm']} mm  tip rms (markers) {s['tip_rms_mm']} mm"
                  f"  false poses {s['false_poses']}  target rms {s['target_rms_mm']} mm"
                  f"  (RANSAC angle rms {s['ransac']['angle_rms_deg']} deg, offset max "
                  f"{s['ransac']['axis_offset_max_mm']} mm)")
        print(f"wrote {out / 'validate.md'}, {out / 'validate.json'} and {len(pages)} montage page(s)")
    return 0


def _cmd_experiment(args) -> int:
    out = _out_dir(args, args.name)
    if args.name == "tank":
        from echoguide.experiments.tank import run_tank_experiment

        result = run_tank_experiment(out, quick=args.quick, seed=args.seed, progress=not args.quiet)
        payload = {"experiment": "tank", "summary": result.summary, "paths": {k: str(v) for k, v in result.paths.items()}}
    elif args.name == "servo":
        from echoguide.experiments.servo import THESIS_CAM_STROKE_MM, run_servo_experiment

        predictors = _predictor_names(args.predictor)  # names checked by argparse
        if args.scene == "heart" and (args.probe_drift or args.stroke_mm):
            raise UsageError("--probe-drift and --stroke-mm apply to --scene tank only")
        default_bpms = (60.0, 90.0, 120.0) if args.scene == "heart" else (20.0, 40.0, 60.0)
        rr_ms = None
        if args.rr_file is not None:
            from echoguide.experiments.rr_series import load_rr_ms

            if args.scene != "heart" or args.bpm or args.variability or args.premature:
                raise UsageError("--rr-file needs --scene heart, and no --bpm, --variability or --premature "
                                 "(the series is the rhythm)")
            try:
                rr_ms = load_rr_ms(args.rr_file)
            except ValueError as exc:
                raise UsageError(f"--rr-file: {exc}") from None
        result = run_servo_experiment(out, bpms=args.bpm or default_bpms, predictors=predictors, seed=args.seed,
                                      quick=args.quick, stroke_mm=args.stroke_mm or THESIS_CAM_STROKE_MM,
                                      variability=args.variability, premature_beat_rate=args.premature,
                                      probe_drift_mm_s=args.probe_drift, duration_s=args.duration,
                                      registration=args.registration, scene=args.scene,
                                      controller=args.controller, plant=_servo_plant(args), rr_ms=rr_ms,
                                      systole_law=_systole_law(args), progress=not args.quiet)
        payload = {"experiment": "servo", "predictors": result.figures,
                   "by_bpm": result.figures[predictors[0]], "settings": result.settings, "paths": result.paths}
    elif args.name == "bode":
        from echoguide.experiments.bode import run_bode_experiment

        result = run_bode_experiment(out, quick=args.quick, progress=not args.quiet)
        s = result.summary
        payload = {"experiment": "bode", "bandwidth_hz": s["bandwidth_hz"], "peak_db": s["peak_db"],
                   "peak_hz": s["peak_hz"], "delay_ms_range_0p5_15hz": s["delay_ms_range_0p5_15hz"],
                   "thesis_bandwidth_hz": s["thesis_bandwidth_hz"], "paths": result.paths}
    else:
        from echoguide.experiments.mitral_pca import run_mitral_pca_experiment

        result = run_mitral_pca_experiment(out, seed=args.seed, progress=not args.quiet)
        s = result.summary
        payload = {"experiment": "mitral-pca", **{k: s[k] for k in (
            "volumes", "n_lost", "eigenvalues_mm2", "eigenvalues_truth_mm2", "pc1_explained", "pc1_explained_truth",
            "pc1_rms_error_mm", "pc1_max_error_mm", "pc1_rms_error_truth_mm", "pc1_max_error_truth_mm",
            "tracking_rms_error_mm", "tracking_max_error_mm", "tracking_error_spread_mm", "eigenvalue_bound_mm2",
            "thesis")}, "paths": result.paths}
    if args.json:
        print(json.dumps(payload, allow_nan=False, default=_json_default))
    else:
        print(result.summary_text())
        for name, path in result.paths.items():
            print(f"  {name}: {path}")
    return 0


def _systole_law(args):
    """--systole-law qt:T60 (T60 * sqrt(RR)) or fixed:T (seconds), --scene heart only; None: the simulator's."""
    spec = args.systole_law
    if spec is None:
        return None
    if args.scene != "heart":
        raise UsageError("--systole-law applies to --scene heart only")
    kind, _, value = spec.partition(":")
    try:
        t = float(value)
    except ValueError:
        t = float("nan")
    if kind not in ("qt", "fixed") or not (0.05 <= t <= 0.6):
        raise UsageError(f"--systole-law: expected qt:T60 or fixed:T with T in 0.05-0.6 s, got {spec!r}")
    return (t, 0.5 if kind == "qt" else 0.0)


def _servo_plant(args) -> dict:
    """The simulated robot's deviation from the nominal plant (experiment servo --plant-*)."""
    plant = {}
    if args.plant_mass_scale is not None:
        plant["mass_scale"] = args.plant_mass_scale
    if args.plant_coulomb:
        plant["coulomb_N"] = args.plant_coulomb
    if args.plant_delay_ms:
        plant["command_delay_s"] = args.plant_delay_ms / 1e3
    return plant


def _predictor_names(names) -> list[str]:
    """The predictors to run, in order, each once ("all": every one, "none" first)."""
    from echoguide.robot.predict import PREDICTORS

    names = list(names or ["none"])
    if "all" in names:
        return list(dict.fromkeys(["none", *PREDICTORS]))
    unknown = [n for n in names if n not in PREDICTORS]
    if unknown:
        raise UsageError(f"--predictor: unknown {', '.join(unknown)}; choose from {', '.join(PREDICTORS)} or all")
    return list(dict.fromkeys(names))


def _json_default(v):
    import numpy as np

    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")


_BENCH_TIME = {  # wall clock of each full run on a 2-core machine (longer under load; --quick: a few seconds)
    "sim": "about 15 s", "track": "about 70 s", "target": "about 25 s", "render": "about 35 s", "stream": "about 90 s",
}

_BENCH_HELP = {
    "sim": "simulator volumes/s at the thesis size and the modern preset, numba vs the numpy reference",
    "track": "instrument tracking speed and accuracy vs the thesis' exhaustive search and RANSAC, on the same "
             "volumes, and accuracy on the physics validation set",
    "target": "X-target tracking on the servo tank, with the instrument present and touching the target",
    "render": "stereo pairs per second at 640 x 480, numba vs the numpy reference",
    "stream": "OpenIGTLink decode latency, sustained (60 s at 25 Hz) and maximum rate, fuzzing",
}


def _output_options(p, *, out_help: str, out_required: bool = False) -> None:
    p.add_argument("--out", type=cli_args.writable_dir, required=out_required, metavar="DIR", help=out_help)
    p.add_argument("--force", action="store_true",
                   help="write into --out even if it already holds files (which may be replaced)")


def build_parser() -> cli_args.ArgumentParser:
    from echoguide import __version__
    from echoguide.benchmarks import BENCHMARKS
    from echoguide.experiments.servo import SETTLE_S as SERVO_SETTLE_S
    from echoguide.robot.predict import PREDICTORS
    from echoguide.sim import MATERIALS

    A = cli_args
    bpm = A.number("per minute", ge=20, le=200)
    fraction = A.number("fraction", ge=0, le=1)
    p = A.ArgumentParser(prog="echoguide", description="Real-time 3D ultrasound guidance toolkit. Ctrl-C or "
                                                       "SIGTERM stops any command (exit status 130 / 143).")
    p.add_argument("--version", action="version", version=f"echoguide {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="the closed loop in real time on the simulator, with the browser viewer",
                       description="Runs the simulated beating-heart servo in real time (25 volumes/s, both "
                                   "trackers, registration, EKG-aided prediction, 1 kHz control of a simulated "
                                   "robot), serves the stereo viewer and prints live metrics; Ctrl-C stops (the "
                                   "metrics and the report are still written; exit status 130). "
                                   "--source igtl://HOST:PORT tracks volumes from an OpenIGTLink sender instead "
                                   "(open loop). --offline simulates a short beating-heart recording, tracks it "
                                   "and writes the files.")
    d.add_argument("--host", default="127.0.0.1", help="viewer address")
    d.add_argument("--port", type=A.port, default=8000, help="viewer port (default 8000; 0 picks a free one)")
    d.add_argument("--scene", type=A.scene(_DEMO_SCENES, _DEMO_SCENE_ALIASES), default="beating-heart",
                   help="beating-heart: the beating heart (default); servo-tank: the thesis' chapter 4 servo "
                        "tank (old spellings: heart, tank)")
    d.add_argument("--source", type=A.igtl_source(playback=False),
                   help="igtl://HOST:PORT (or igtl://:PORT?listen): track volumes from an OpenIGTLink sender "
                        "instead of the simulator (default: the simulator)")
    d.add_argument("--robot", type=_robot_spec, metavar="igtl://HOST:PORT",
                   help="with --source: close the loop on a robot over OpenIGTLink (wrist set points out as "
                        "TRANSFORM TargetPose, its CurrentPose read back); needs --port-calibration")
    d.add_argument("--port-calibration", metavar="FILE", type=A.existing_file,
                   help="with --robot: the robot's port calibration (JSON: port_mm, shaft_length_mm, roll_rad)")
    d.add_argument("--ekg", type=_ekg_spec, metavar="lsl://NAME",
                   help="with --robot: R-peaks from an EKG streamed over Lab Streaming Layer (needs pylsl, neurokit2)")
    d.add_argument("--tip-offset-mm", type=_vector3, default=(0.0, 0.0, 5.0), metavar="X,Y,Z",
                   help="with --robot: the tip's desired position relative to the target, us frame (default 0,0,5; "
                        "write --tip-offset-mm=-4,0,-5 for a negative first value)")
    d.add_argument("--bpm", type=bpm, default=60.0, help="heart rate, or the tank's cam rate, per minute (20-200)")
    d.add_argument("--seed", type=A.seed, default=0, help="scene and speckle seed")
    d.add_argument("--predictor", default="ekg-fourier", choices=("none", "fourier-ekf", "ekg-fourier"),
                   help="motion predictor")
    d.add_argument("--imaging-delay-ms", type=A.non_negative_float("ms"), default=30.0, metavar="MS",
                   help="modelled scanner-to-PC delay of each volume (default 30 ms, the thesis')")
    d.add_argument("--trackers", choices=("process", "thread"), default="process",
                   help="run the trackers in child processes, one each (default: their own GIL, away from "
                        "the 1 kHz control loop), or in a thread of this one")
    d.add_argument("--simulator", choices=("process", "thread"), default="process",
                   help="render the built-in simulator (the stand-in for the scanner) in a child process "
                        "(default: its low priority and its GIL kept away from the control loop) or in a "
                        "thread of this one")
    d.add_argument("--duration", type=A.positive_float("s"), metavar="S",
                   help="stop after this many seconds (default: run until Ctrl-C)")
    d.add_argument("--report", metavar="DIR", type=A.writable_dir,
                   help="write an HTML report of the run (plots, tables) into DIR (checked writable at the "
                        "start; refused if it holds files, unless --force)")
    A.add_instrument_option(d, default=None, default_help="the scene's: anchor-driver in beating-heart, "
                            "servo-anchor-driver in servo-tank; anchor-driver with --source",
                            note="on the built-in simulator also what it draws, in the scene's materials")
    d.add_argument("--headless", action="store_true", help="no viewer")
    d.add_argument("--json", action="store_true", help="print the final metrics as one JSON object")
    d.add_argument("--offline", action="store_true", help="the recording demo (files, no viewer)")
    d.add_argument("--out", type=A.writable_dir, metavar="DIR",
                   help="--offline: output folder (default: ./echoguide-out/demo, or demo-2, demo-3 ... "
                        "if taken)")
    d.add_argument("--seconds", type=A.number("s", gt=0, le=60), default=2.0, metavar="S",
                   help="--offline: length of the sequence (default 2 s, at most 60 s)")
    d.add_argument("--force", action="store_true",
                   help="replace the files of an earlier run in --out / --report")
    d.add_argument("--quiet", action="store_true", help="no progress bar / metrics / status lines")
    d.set_defaults(func=_cmd_demo)

    s = sub.add_parser("simulate", help="simulate a scene into a Slicer .seq.nrrd recording",
                       description="Simulate a scene. tank: the stage steps through the Fig. 3.5 protocol "
                                   "(phi 0-60 deg x 5 positions), one position per volume; beating-heart: "
                                   "instrument and X target in a beating left heart; servo-tank: the X "
                                   "target on a 1-D cam with the chapter 4 anchor driver.")
    s.add_argument("--scene", type=A.scene(), required=True,
                   help=f"{', '.join(A.SCENE_NAMES)} (heart: old spelling of beating-heart)")
    s.add_argument("--frames", type=A.positive_int("volumes"), required=True, metavar="N", help="number of volumes")
    s.add_argument("--out", type=A.writable_file(".seq.nrrd"), required=True, metavar="FILE",
                   help="FILE.seq.nrrd (refused if it exists, unless --force)")
    s.add_argument("--force", action="store_true", help="replace an existing --out file and its sidecar")
    s.add_argument("--preview", action="store_true", help="also write FILE-preview.png (slices + MIPs)")
    s.add_argument("--probe", choices=("thesis", "modern"), default="thesis",
                   help="probe preset: thesis (the thesis' probe, 128 x 48 x 204) or modern (256^3, pyramidal)")
    s.add_argument("--pyramidal", action="store_true", help="zero voxels outside the scanned pyramid")
    s.add_argument("--bpm", type=bpm, default=60.0,
                   help="beating-heart and servo-tank: heart or cam rate, per minute (20-200)")
    s.add_argument("--variability", type=fraction, default=0.0,
                   help="beating-heart: beat-to-beat RR variability (fraction, 0-1)")
    s.add_argument("--instrument", choices=("rod", "anchor-driver", "servo-anchor-driver"),
                   help="instrument (default: the scene's; tank: 5.2 mm tape-coated rod)")
    s.add_argument("--material", choices=sorted(MATERIALS),
                   help="instrument surface material (default: the instrument's)")
    s.add_argument("--seed", type=A.seed, default=0, help="scene and speckle seed")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    e = sub.add_parser("experiment", help="reproduce a thesis experiment (JSON, PNG plots, markdown table)",
                       description="Each experiment writes into --out (default ./echoguide-out/NAME, or NAME-2, "
                                   "NAME-3 ... when taken, so that no run overwrites another's); "
                                   "'echoguide experiment NAME --help' lists its options.")
    esub = e.add_subparsers(dest="name", required=True, metavar="NAME")

    def experiment(name: str, help: str, *, quick: bool = True, seed: bool = True):
        x = esub.add_parser(name, help=help, description=help)
        _output_options(x, out_help=f"output folder (default: ./echoguide-out/{name}, or {name}-2 ... if taken; "
                                    "an --out that holds files is refused unless --force)")
        if quick:
            x.add_argument("--quick", action="store_true", help="a short version (smoke test)")
        if seed:
            x.add_argument("--seed", type=A.seed, default=0, help="scene, speckle and rhythm seed")
        x.add_argument("--json", action="store_true", help="print one JSON object with the figures")
        x.add_argument("--quiet", action="store_true", help="no progress bar")
        return x

    experiment("tank", "thesis Figs. 3.6-3.8: materials x phi x positions on simulated tank volumes, "
                       "anchor driver")
    g = experiment("servo", "thesis Figs. 4.6-4.7: the robot keeps the tip at an offset from the cam-driven X "
                            "target; tip error RMS/max and lag per cam rate and predictor")
    g.add_argument("--bpm", type=bpm, nargs="+", help="cam or heart rates per minute, each 20-200 (default 20 40 60; "
                                                      "--scene heart: 60 90 120)")
    g.add_argument("--predictor", nargs="+", choices=(*PREDICTORS, "all"), metavar="PREDICTOR",
                   help=f"{', '.join(PREDICTORS)} or all (default none: the thesis)")
    g.add_argument("--stroke-mm", type=A.positive_float("mm"),
                   help="cam travel peak to peak (default 5 mm, from the thesis' figures)")
    g.add_argument("--variability", type=fraction, default=0.0, help="beat-to-beat RR variability (fraction, 0-1)")
    g.add_argument("--premature", type=A.number("fraction", ge=0, le=0.5), default=0.0,
                   help="fraction of premature beats, 0-0.5 (with --variability: per-beat errors and the recovery "
                        "after each premature beat are reported, see echoguide.experiments.rhythm)")
    g.add_argument("--probe-drift", type=A.number("mm/s"), default=0.0,
                   help="probe drift relative to the robot (mm/s)")
    g.add_argument("--duration", type=A.number("s", gt=SERVO_SETTLE_S + 1.0), metavar="S",
                   help=f"seconds per run, over {SERVO_SETTLE_S + 1.0:g} (default {SERVO_SETTLE_S:g} s settling "
                        "+ max(10 s, 4 cycles); --quick: + 4 s)")
    g.add_argument("--scene", choices=("tank", "heart"), default="tank",
                   help="tank: the thesis' cam-driven X target (default); heart: the X fiducial on the simulated "
                        "beating heart's mitral annulus (the human motion, 14.4 mm peak to peak)")
    g.add_argument("--controller", choices=("pd", "feedforward"),
                   help="pd: the thesis' PD with velocity feed-forward; feedforward: plus the predicted trajectory "
                        "through the robot's online-identified dynamics (default: pd on the tank, feedforward on "
                        "the heart; the 'none' predictor is the thesis' PD either way)")
    g.add_argument("--rr-file", type=A.existing_file, metavar="FILE",
                   help="--scene heart: replay a recorded RR-interval series (ms, one per line, or .npy) as the "
                        "heart's rhythm, at its own rate (default duration: settling + 60 s)")
    g.add_argument("--systole-law", metavar="LAW",
                   help="--scene heart: another systole law than the simulator's 0.35 s * sqrt(RR): qt:T60 "
                        "(T60 * sqrt(RR), e.g. qt:0.30) or fixed:T (a fixed systole of T s, e.g. fixed:0.30)")
    g.add_argument("--plant-mass-scale", type=A.number("factor", gt=0, le=10), metavar="X",
                   help="robustness: the simulated robot's mass times X (the controller is not told)")
    g.add_argument("--plant-coulomb", type=A.number("N", ge=0, le=2), default=0.0, metavar="N",
                   help="robustness: dry friction on the simulated robot's axes (N)")
    g.add_argument("--plant-delay-ms", type=A.number("ms", ge=0, le=20), default=0.0, metavar="MS",
                   help="robustness: extra delay before a commanded force acts (ms)")
    g.add_argument("--registration", choices=("trajectory", "thesis"), default="trajectory",
                   help="robot-to-ultrasound registration: rotation from the tip's motion and the shaft axis, "
                        "drift-aware (default), or the thesis' clustering of full poses (Eqs. 4.8-4.12)")
    experiment("bode", "thesis Fig. 4.4: the closed loop's frequency response and -3 dB bandwidth", seed=False)
    experiment("mitral-pca", "thesis Fig. 4.3: PCA of the X fiducial tracked on the annulus over one beat, "
                             "against the ground truth", quick=False)
    e.set_defaults(func=_cmd_experiment)

    r = sub.add_parser("render", help="ray-cast a recording to PNG frames (mono or stereo, with overlays)")
    r.add_argument("file", type=A.existing_file, metavar="FILE.seq.nrrd", help="the recording to render")
    r.add_argument("--stereo", choices=("mono", "side-by-side", "top-bottom", "anaglyph"), default="mono",
                   help="one view, or a stereo pair side by side, top and bottom or as a red-cyan anaglyph")
    r.add_argument("--overlays", type=A.json_file, metavar="POSES.json",
                   help="POSES.json: a list of frames or a sidecar (FILE.seq.json) with 'frames' holding "
                        "instrument_tip_mm/instrument_direction/target_* fields (default: none)")
    _output_options(r, out_help="output folder for frame_00000.png ... (refused if it holds files, unless "
                                "--force)", out_required=True)
    r.add_argument("--width", type=A.number("pixels", ge=1, le=8192, integer=True), default=640,
                   help="image width per view")
    r.add_argument("--height", type=A.number("pixels", ge=1, le=8192, integer=True), default=480,
                   help="image height per view")
    r.add_argument("--azimuth", type=A.number("degrees"), default=20.0, help="view azimuth, degrees (default 20)")
    r.add_argument("--elevation", type=A.number("degrees"), default=10.0,
                   help="view elevation, degrees (default 10)")
    r.add_argument("--step", type=A.number("voxels", gt=0, le=64), default=1.0,
                   help="ray step in voxels (default 1)")
    r.add_argument("--mp4", action="store_true", help="also write frames.mp4 (needs imageio and imageio-ffmpeg)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_render)

    v = sub.add_parser("validate", help="run both trackers (default settings) on a folder of labelled volumes",
                       description="Run the instrument and target trackers, with default settings, and the "
                                   "RANSAC peer on every labelled volume of FOLDER (NAME.nrrd + NAME.json, or "
                                   "NAME.seq.nrrd + NAME.seq.json; the label format is in the README). Prints "
                                   "per-volume errors and a summary (linear and pyramidal fields of view apart); "
                                   "writes validate.md, validate.json and PNG montages to --out.")
    v.add_argument("folder", type=A.existing_dir, metavar="FOLDER", help="folder of labelled volumes, e.g. validation/physics/volumes")
    _output_options(v, out_help="output folder (default: ./echoguide-out/validate, or validate-2 ... if taken; an "
                                "--out that holds files is refused unless --force)")
    v.add_argument("--json", action="store_true", help="print one JSON object (summary and output paths)")
    v.add_argument("--no-ransac", action="store_true", help="skip the RANSAC peer")
    v.add_argument("--gate", choices=("adaptive", "thesis"), default="adaptive",
                   help="the instrument tracker's NCC gate: fitted to the data (default) or the thesis' fixed "
                        "template and 0.85, to show the difference")
    A.add_instrument_option(v, default=None, default_help="each volume's labelled diameter and markers",
                            note="given, every volume is tracked with this one")
    v.add_argument("--no-montages", action="store_true", help="skip the PNG montages")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_validate)

    b = sub.add_parser("bench", help="run a benchmark and print one JSON object",
                       formatter_class=A.RawDescriptionHelpFormatter,
                       description="Benchmarks, each timing its baseline in the same run, on the same volumes:\n"
                                   + "".join(textwrap.fill(f"{n} ({_BENCH_TIME.get(n, 'time unknown')}): "
                                                           f"{_BENCH_HELP.get(n, 'see echoguide.benchmarks')}", 88,
                                                           initial_indent="  ", subsequent_indent="    ") + "\n"
                                             for n in sorted(BENCHMARKS))
                                   + "Times are for a 2-core machine (longer under load); --quick: a few seconds.\n"
                                     "Progress goes to stderr (--quiet: none), the JSON to stdout.")
    b.add_argument("name", choices=sorted(BENCHMARKS), metavar="NAME",
                   help=f"one of {', '.join(sorted(BENCHMARKS))} (see above)")
    b.add_argument("--json", action="store_true", help="compact one-line JSON")
    b.add_argument("--quick", action="store_true", help="few repetitions (smoke test)")
    b.add_argument("--quiet", action="store_true", help="no progress line (on stderr: never in the JSON)")
    b.set_defaults(func=_cmd_bench)
    from echoguide.stream.commands import add_commands as _add_stream_commands
    _add_stream_commands(sub)
    return p


class Interrupted(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM (and SIGINT), so that every ``finally`` clean-up runs.

    A ``KeyboardInterrupt``, so the commands that stop gracefully on Ctrl-C (the live demo, serve,
    record) stop the same way on SIGTERM.
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _Signals:
    """SIGINT and SIGTERM raise :class:`Interrupted` once (a second one while cleaning up is ignored)."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            raise Interrupted(signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _close_progress_bars(*, interrupted: bool = False) -> None:
    """Close the progress bars an exception left open, so that the next line starts on a line of its own.

    A signal can land while a bar is half written (inside its own write), and its close() then leaves
    the cursor mid-line: after an interruption (or with a bar open), a carriage return (and, on a
    terminal, clearing the line) puts the next message at the start of the line whatever the bar left.
    """
    tqdm = sys.modules.get("tqdm")
    bars = list(getattr(getattr(tqdm, "tqdm", None), "_instances", None) or [])
    for bar in bars:
        try:
            bar.close()
        except Exception:  # pragma: no cover - a bar already half torn down
            pass
    if bars or (interrupted and tqdm is not None):
        try:
            sys.stderr.write("\r\033[K" if sys.stderr.isatty() else "\r")
        except (OSError, ValueError):  # pragma: no cover - stderr closed
            pass


_SIGNAL_WORDS = {signal.SIGINT: "interrupted (Ctrl-C)", signal.SIGTERM: "terminated (SIGTERM)"}


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit status (2: a bad argument, 130 / 143: stopped by SIGINT / SIGTERM)."""
    signals = _Signals()
    prefix = "echoguide"
    with signals:
        try:
            parser = build_parser()
            args = parser.parse_args(argv)
            prefix = f"echoguide {args.command}" + (f" {args.name}" if args.command == "experiment" else "")
            try:
                rc = int(args.func(args) or 0)
            except (UsageError, ValueError, TypeError, OSError) as exc:
                _remove_empty_new_dirs()
                if signals.signum is None:
                    _close_progress_bars()
                    print(f"{prefix}: error: {exc}", file=sys.stderr)
                    return 2
                logger.debug("after %s: %s", signals.signum, exc)  # a failure of the interrupted work's wind-down
                raise Interrupted(signals.signum) from None
            except BaseException:  # Ctrl-C / SIGTERM, or a bug: no empty output folder left behind either
                _remove_empty_new_dirs()
                raise
            finally:
                _NEW_DIRS.clear()
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", None) or signals.signum or signal.SIGINT
            _close_progress_bars(interrupted=True)
            print(f"{prefix}: {_SIGNAL_WORDS.get(signum, 'stopped')}", file=sys.stderr, flush=True)
            return 128 + int(signum)
    if signals.signum is not None:  # a command that stops gracefully (demo, serve, record) did
        return 128 + int(signals.signum)
    return rc


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
