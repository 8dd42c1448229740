"""The ``echoguide`` command: demo, simulate, bench."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from echoguide.stream.commands import _positive_float  # one definition for every command's arguments

logger = logging.getLogger(__name__)

__all__ = ["main"]


def _positive_int(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def _seq_path(text: str) -> Path:
    p = Path(text)
    if not p.name.endswith(".seq.nrrd"):
        raise argparse.ArgumentTypeError(f"output must end in .seq.nrrd, got {text}")
    return p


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

    out.parent.mkdir(parents=True, exist_ok=True)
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
        inst = Instrument(inst.diameter_mm, material, inst.length_mm, inst.markers)
    return inst


def _cmd_simulate(args) -> int:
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


def _cmd_demo(args) -> int:
    if not args.offline:
        from echoguide.demo import run_demo
        from echoguide.scanner_process import ScannerProcessError
        from echoguide.tracker_process import TrackerProcessError

        try:
            m = run_demo(scene=args.scene, source=args.source, host=args.host, port=args.port, bpm=args.bpm,
                         seed=args.seed, predictor=args.predictor, imaging_delay_s=args.imaging_delay_ms / 1e3,
                         duration_s=args.duration, headless=args.headless, report_dir=args.report,
                         print_metrics=not (args.quiet or args.json), tracker_process=args.trackers == "process",
                         simulator_process=args.simulator == "process")
        except (ValueError, OSError, TrackerProcessError, ScannerProcessError) as exc:
            print(f"echoguide demo: {exc}", file=sys.stderr)
            return 2
        if args.report and not args.json:
            print(f"echoguide demo: report at {Path(m['report']).resolve()}")
        if args.json:
            print(json.dumps(m, allow_nan=False, default=_json_default))
        return 0
    return _offline_demo(args)


def _offline_demo(args) -> int:
    from echoguide.sim import BeatingHeartScene

    out_dir = Path(args.out)
    n = max(1, int(round(args.seconds * 25)))
    scene = BeatingHeartScene(seed=args.seed, bpm=args.bpm, duration_s=args.seconds + 5.0)
    print(f"echoguide demo: simulating {args.seconds:g} s of a beating heart at {args.bpm:g} bpm "
          f"({n} volumes of {'x'.join(map(str, scene.probe.shape_xyz))} voxels)")
    result = simulate_to_file(scene, n, out_dir / "demo.seq.nrrd", preview=True, progress=not args.quiet)
    print(f"  recording : {Path(result['recording']).resolve()}  (open in 3D Slicer: File > Add Data)")
    print(f"  truth     : {Path(result['sidecar']).resolve()}")
    print(f"  preview   : {Path(result['preview']).resolve()}")
    print(f"  simulated in {result['simulate_s']:.2f} s ({n / max(result['simulate_s'], 1e-9):.0f} volumes/s)")
    summary = track_recording(Path(result["recording"]), out_dir / "demo-tracking.json")
    print(f"  tracking  : instrument in {summary['instrument']['tracked']}/{n} volumes "
          f"(axis RMS {summary['instrument']['angle_rms_deg']} deg, tip RMS {summary['instrument']['tip_rms_mm']} mm), "
          f"target in {summary['target']['tracked']}/{n} (RMS {summary['target']['rms_mm']} mm), "
          f"{summary['ms_per_volume']} ms per volume")
    print(f"  poses     : {(out_dir / 'demo-tracking.json').resolve()}")
    return 0


def track_recording(recording: Path, out_json: Path) -> dict:
    """Run the instrument and target trackers over a recording; write per-frame poses and a summary."""
    import math

    import numpy as np

    from echoguide import geometry, io
    from echoguide.sim import Instrument
    from echoguide.track import InstrumentModel, InstrumentTracker, TargetTracker

    rec = io.read_sequence(recording)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(Instrument.anchor_driver()))
    ttrack = TargetTracker()
    frames, angs, tips, terrs = [], [], [], []
    t0 = time.perf_counter()
    for n, vol in enumerate(rec.volumes):
        ip = itrack.update(vol)
        tp = ttrack.update(vol, exclude=ip)
        truth = rec.frames[n] if rec.frames else {}
        entry = {"t_s": vol.timestamp_s, "instrument_status": ip.status, "target_status": tp.status,
                 "instrument_tip_mm": None if ip.tip_mm is None else ip.tip_mm.tolist(),
                 "instrument_direction": None if ip.direction is None else ip.direction.tolist(),
                 "target_position_mm": None if tp.position_mm is None else tp.position_mm.tolist()}
        if ip.found and truth.get("instrument_tip_mm") is not None:
            angs.append(math.degrees(geometry.line_angle_rad(ip.direction, np.asarray(truth["instrument_direction"]))))
            tips.append(float(np.linalg.norm(ip.tip_mm - np.asarray(truth["instrument_tip_mm"]))))
        if tp.found and truth.get("target_position_mm") is not None:
            terrs.append(float(np.linalg.norm(tp.position_mm - np.asarray(truth["target_position_mm"]))))
        frames.append(entry)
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

    rec = io.read_sequence(args.file)
    frames = None
    if args.overlays is not None:
        doc = json.loads(Path(args.overlays).read_text())
        frames = doc.get("frames") if isinstance(doc, dict) else doc
        if not isinstance(frames, list) or len(frames) != len(rec.volumes):
            raise ValueError(f"--overlays: expected a list of {len(rec.volumes)} frames (or a sidecar with "
                             f"'frames'), got {type(frames).__name__} of length {len(frames or [])}")
    out = Path(args.out)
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

    fn = BENCHMARKS[args.name]
    result = fn(quick=args.quick)
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def _cmd_validate(args) -> int:
    from echoguide import io
    from echoguide.validation import evaluate, load_labelled_folder, summarize_by_field_of_view
    from echoguide.validation.report import markdown_table, write_montages

    volumes = load_labelled_folder(args.folder)
    results = evaluate(volumes, ransac=not args.no_ransac, progress=not (args.quiet or args.json), gate=args.gate)
    summary = summarize_by_field_of_view(results)
    out = Path(args.out) if args.out else Path("echoguide-out") / "validate"
    out.mkdir(parents=True, exist_ok=True)
    (out / "validate.md").write_text(markdown_table(results, summary), encoding="utf-8")
    pages = [] if args.no_montages else write_montages(out, volumes, results)
    doc = {"folder": str(args.folder), "gate": args.gate, "summary": summary, "volumes": [r.to_dict() for r in results],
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
    out = Path(args.out) if args.out else Path("echoguide-out") / args.name
    if args.name == "tank":
        from echoguide.experiments.tank import run_tank_experiment

        result = run_tank_experiment(out, quick=args.quick, seed=args.seed, progress=not (args.quiet or args.json))
        payload = {"experiment": "tank", "summary": result.summary, "paths": {k: str(v) for k, v in result.paths.items()}}
    elif args.name == "servo":
        from echoguide.experiments.servo import THESIS_CAM_STROKE_MM, run_servo_experiment

        predictors = _predictor_names(args.predictor)
        result = run_servo_experiment(out, bpms=args.bpm or (20.0, 40.0, 60.0), predictors=predictors, seed=args.seed,
                                      quick=args.quick, stroke_mm=args.stroke_mm or THESIS_CAM_STROKE_MM,
                                      variability=args.variability, premature_beat_rate=args.premature,
                                      probe_drift_mm_s=args.probe_drift, duration_s=args.duration,
                                      registration=args.registration, progress=not (args.quiet or args.json))
        payload = {"experiment": "servo", "predictors": result.figures,
                   "by_bpm": result.figures[predictors[0]], "settings": result.settings, "paths": result.paths}
    elif args.name == "bode":
        from echoguide.experiments.bode import run_bode_experiment

        result = run_bode_experiment(out, quick=args.quick)
        s = result.summary
        payload = {"experiment": "bode", "bandwidth_hz": s["bandwidth_hz"], "peak_db": s["peak_db"],
                   "peak_hz": s["peak_hz"], "delay_ms_range_0p5_15hz": s["delay_ms_range_0p5_15hz"],
                   "thesis_bandwidth_hz": s["thesis_bandwidth_hz"], "paths": result.paths}
    else:
        from echoguide.experiments.mitral_pca import run_mitral_pca_experiment

        result = run_mitral_pca_experiment(out, seed=args.seed, progress=not (args.quiet or args.json))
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


def _predictor_names(names) -> list[str]:
    from echoguide.robot.predict import PREDICTORS

    names = list(names or ["none"])
    if "all" in names:
        return list(dict.fromkeys(["none", *PREDICTORS]))
    unknown = [n for n in names if n != "none" and n not in PREDICTORS]
    if unknown:
        raise ValueError(f"unknown predictor(s) {unknown}; choose from none, all, {', '.join(PREDICTORS)}")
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


def build_parser() -> argparse.ArgumentParser:
    from echoguide import __version__
    from echoguide.benchmarks import BENCHMARKS
    from echoguide.sim import MATERIALS, SCENES

    p = argparse.ArgumentParser(prog="echoguide", description="Real-time 3D ultrasound guidance toolkit.")
    p.add_argument("--version", action="version", version=f"echoguide {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="the closed loop in real time on the simulator, with the browser viewer",
                       description="Runs the simulated beating-heart servo in real time (25 volumes/s, both "
                                   "trackers, registration, EKG-aided prediction, 1 kHz control of a simulated "
                                   "robot), serves the stereo viewer and prints live metrics; Ctrl-C stops. "
                                   "--source igtl://HOST:PORT tracks volumes from an OpenIGTLink sender instead "
                                   "(open loop). --offline simulates a short beating-heart recording, tracks it "
                                   "and writes the files.")
    d.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1)")
    d.add_argument("--port", type=int, default=8000, help="viewer port (default 8000; 0 picks a free one)")
    d.add_argument("--scene", choices=("heart", "tank"), default="heart",
                   help="heart: the beating heart (default); tank: the thesis' chapter 4 servo tank")
    d.add_argument("--source", help="igtl://HOST:PORT (or igtl://:PORT?listen): track volumes from an "
                                    "OpenIGTLink sender instead of the simulator")
    d.add_argument("--bpm", type=_positive_float, default=60.0,
                   help="heart rate, or the tank's cam rate, per minute (default 60)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--predictor", default="ekg-fourier", choices=("none", "fourier-ekf", "ekg-fourier"),
                   help="motion predictor (default ekg-fourier)")
    d.add_argument("--imaging-delay-ms", type=float, default=30.0,
                   help="modelled scanner-to-PC delay of each volume (default 30 ms, the thesis')")
    d.add_argument("--trackers", choices=("process", "thread"), default="process",
                   help="run the trackers in child processes, one each (default: their own GIL, away from "
                        "the 1 kHz control loop), or in a thread of this one")
    d.add_argument("--simulator", choices=("process", "thread"), default="process",
                   help="render the built-in simulator (the stand-in for the scanner) in a child process "
                        "(default: its low priority and its GIL kept away from the control loop) or in a "
                        "thread of this one")
    d.add_argument("--duration", type=_positive_float,
                   help="stop after this many seconds (default: run until Ctrl-C)")
    d.add_argument("--report", metavar="DIR", help="write an HTML report of the run (plots, tables) into DIR")
    d.add_argument("--headless", action="store_true", help="no viewer")
    d.add_argument("--json", action="store_true", help="print the final metrics as one JSON object")
    d.add_argument("--offline", action="store_true", help="the recording demo (files, no viewer)")
    d.add_argument("--out", default="echoguide-out", help="--offline: output folder (default: ./echoguide-out)")
    d.add_argument("--seconds", type=float, default=2.0, help="--offline: length of the sequence (default 2 s)")
    d.add_argument("--quiet", action="store_true", help="no progress bar / metrics lines")
    d.set_defaults(func=_cmd_demo)

    s = sub.add_parser("simulate", help="simulate a scene into a Slicer .seq.nrrd recording",
                       description="Simulate a scene. tank: the stage steps through the Fig. 3.5 protocol "
                                   "(phi 0-60 deg x 5 positions), one position per volume; beating-heart: "
                                   "instrument and X target in a beating left heart; servo-tank: the X "
                                   "target on a 1-D cam with the chapter 4 anchor driver.")
    s.add_argument("--scene", choices=sorted(SCENES), required=True)
    s.add_argument("--frames", type=_positive_int, required=True)
    s.add_argument("--out", type=_seq_path, required=True, help="FILE.seq.nrrd")
    s.add_argument("--preview", action="store_true", help="also write FILE-preview.png (slices + MIPs)")
    s.add_argument("--probe", choices=("thesis", "modern"), default="thesis")
    s.add_argument("--pyramidal", action="store_true", help="zero voxels outside the scanned pyramid")
    s.add_argument("--bpm", type=float, default=60.0)
    s.add_argument("--variability", type=float, default=0.0, help="beat-to-beat RR variability (fraction)")
    s.add_argument("--instrument", choices=("rod", "anchor-driver", "servo-anchor-driver"),
                   help="instrument (default: the scene's; tank: 5.2 mm tape-coated rod)")
    s.add_argument("--material", choices=sorted(MATERIALS), help="instrument surface material")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    e = sub.add_parser("experiment", help="reproduce a thesis experiment (JSON, PNG plots, markdown table)",
                       description="tank: Figs. 3.6-3.8 (materials x phi x positions, anchor driver); servo: Figs. "
                                   "4.6-4.7 (robot keeps the tip at an offset from the cam-driven X target); bode: "
                                   "Fig. 4.4 (closed-loop frequency response); mitral-pca: Fig. 4.3 (PCA of the X "
                                   "fiducial tracked on the annulus, against the ground truth).")
    e.add_argument("name", choices=("tank", "servo", "bode", "mitral-pca"))
    e.add_argument("--out", help="output folder (default: ./echoguide-out/NAME)")
    e.add_argument("--quick", action="store_true", help="a short version (smoke test)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--json", action="store_true", help="print one JSON object with the figures")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    g = e.add_argument_group("servo")
    g.add_argument("--bpm", type=float, nargs="+", help="cam rates (default 20 40 60)")
    g.add_argument("--predictor", nargs="+", help="none (the thesis), all, or predictor names (default none)")
    g.add_argument("--stroke-mm", type=float, help="cam travel peak to peak (default 5 mm, from the thesis' figures)")
    g.add_argument("--variability", type=float, default=0.0, help="beat-to-beat RR variability (fraction)")
    g.add_argument("--premature", type=float, default=0.0,
                   help="fraction of premature beats (with --variability: per-beat errors and the recovery after "
                        "each premature beat are reported, see echoguide.experiments.rhythm)")
    g.add_argument("--probe-drift", type=float, default=0.0, help="probe drift relative to the robot (mm/s)")
    g.add_argument("--duration", type=float, help="seconds per run (default 3 s settling + max(10 s, 4 cycles))")
    g.add_argument("--registration", choices=("trajectory", "thesis"), default="trajectory",
                   help="robot-to-ultrasound registration: rotation from the tip's motion and the shaft axis, "
                        "drift-aware (default), or the thesis' clustering of full poses (Eqs. 4.8-4.12)")
    e.set_defaults(func=_cmd_experiment)

    r = sub.add_parser("render", help="ray-cast a recording to PNG frames (mono or stereo, with overlays)")
    r.add_argument("file", help="FILE.seq.nrrd")
    r.add_argument("--stereo", choices=("mono", "side-by-side", "top-bottom", "anaglyph"), default="mono")
    r.add_argument("--overlays", help="POSES.json: a list of frames or a sidecar (FILE.seq.json) with 'frames' "
                                      "holding instrument_tip_mm/instrument_direction/target_* fields")
    r.add_argument("--out", required=True, help="output folder for frame_00000.png ...")
    r.add_argument("--width", type=_positive_int, default=640)
    r.add_argument("--height", type=_positive_int, default=480)
    r.add_argument("--azimuth", type=float, default=20.0, help="view azimuth, degrees (default 20)")
    r.add_argument("--elevation", type=float, default=10.0, help="view elevation, degrees (default 10)")
    r.add_argument("--step", type=float, default=1.0, help="ray step in voxels (default 1)")
    r.add_argument("--mp4", action="store_true", help="also write frames.mp4 (needs imageio and imageio-ffmpeg)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_render)

    v = sub.add_parser("validate", help="run both trackers (default settings) on a folder of labelled volumes",
                       description="Run the instrument and target trackers, with default settings, and the "
                                   "RANSAC peer on every labelled volume of FOLDER (NAME.nrrd + NAME.json, or "
                                   "NAME.seq.nrrd + NAME.seq.json; the label format is in the README). Prints "
                                   "per-volume errors and a summary (linear and pyramidal fields of view apart); "
                                   "writes validate.md, validate.json and PNG montages to --out.")
    v.add_argument("folder", help="folder of labelled volumes, e.g. validation/physics/volumes")
    v.add_argument("--out", help="output folder (default: ./echoguide-out/validate)")
    v.add_argument("--json", action="store_true", help="print one JSON object (summary and output paths)")
    v.add_argument("--no-ransac", action="store_true", help="skip the RANSAC peer")
    v.add_argument("--gate", choices=("adaptive", "thesis"), default="adaptive",
                   help="the instrument tracker's NCC gate: fitted to the data (default) or the thesis' fixed "
                        "template and 0.85, to show the difference")
    v.add_argument("--no-montages", action="store_true", help="skip the PNG montages")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_validate)

    b = sub.add_parser("bench", help="run a benchmark and print one JSON object")
    b.add_argument("name", choices=sorted(BENCHMARKS))
    b.add_argument("--json", action="store_true", help="compact one-line JSON")
    b.add_argument("--quick", action="store_true", help="few repetitions (smoke test)")
    b.set_defaults(func=_cmd_bench)
    from echoguide.stream.commands import add_commands as _add_stream_commands
    _add_stream_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, OSError) as exc:
        print(f"echoguide {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
