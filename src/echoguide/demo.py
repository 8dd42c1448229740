"""``echoguide demo``: the closed loop in real time on the built-in simulator, shown in the browser viewer.

The default scene is the simulated beating heart
(:func:`echoguide.sim.rigs.servo_heart_rig`): the probe on the apex, the
mitral annulus moving with the human valve motion, the X fiducial on the
annuloplasty ring, and a robot-held anchor driver entering through the
left-atrial wall that keeps its tip 5 mm from the fiducial.
``scene="servo-tank"`` runs the thesis' chapter 4 tank instead
(:func:`echoguide.sim.rigs.servo_tank_rig`); ``"heart"`` and ``"tank"`` are
the older spellings of the two.
Volumes come at 25 Hz with the 30 ms imaging delay; both trackers run in
their own threads, then the registration filter, the EKG-aided motion
predictor with feed-forward and the 1 kHz controller driving the simulated
robot (:class:`echoguide.runtime.servo_loop.RealtimeServo`, on the simulated
devices of :func:`echoguide.runtime.simulated.simulated_devices`). The viewer
(:mod:`echoguide.web`) shows the live volume in stereo with the tracked
instrument, target and port.

``instrument`` (an instrument description, :mod:`echoguide.instruments`) sets
what the trackers look for and what the simulator draws: its diameter,
length and markers in the scene's own instrument's materials.

``source="igtl://HOST:PORT"`` takes volumes from an OpenIGTLink sender
instead: the trackers and the viewer run on them
(:class:`echoguide.runtime.tracking_loop.RealtimeTracking`); no simulated robot is in
those images, so the loop is open. With ``robot="igtl://HOST:PORT"`` as well
(and the robot's port calibration file) the loop closes on outside devices
only: the robot over OpenIGTLink (:class:`echoguide.stream.robot_bridge.IgtlRobot`)
and, with ``ekg="lsl://NAME"``, the R-peaks of an EKG streamed over Lab
Streaming Layer (:class:`echoguide.lsl.LslEkgSource`).
"""

from __future__ import annotations

import functools
import importlib
import logging
import math
import os
import threading
import time

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["SCENES", "SCENE_ALIASES", "build_demo", "run_demo", "drawn_instrument", "kernels_cached"]

SCENES = ("beating-heart", "servo-tank")
"""The demo's scenes, named as everywhere else (:data:`echoguide.sim.SCENES`)."""

SCENE_ALIASES = {"heart": "beating-heart", "tank": "servo-tank"}
"""The demo's older spellings, still accepted (``tank`` here is the chapter 4 servo tank)."""

_KERNEL_MODULES = ("echoguide.sim._kernels", "echoguide.track._radon_kernels", "echoguide.track._search_kernels")

SETTLE_S = 5.0
"""Registration and the robot's first approach: not counted in the run's tip error figures."""


def build_demo(*, scene: str = "beating-heart", bpm: float = 60.0, seed: int = 0, predictor: str = "ekg-fourier",
               imaging_delay_s: float = 0.030, on_volume=None, on_state=None, tracker_process: bool = True,
               simulator_process: bool = True, instrument=None):
    """The real-time servo of the demo (not started); kernels are compiled before it returns.

    ``instrument``: an instrument description (:func:`echoguide.instruments.load_instrument`) that
    both the trackers use and the simulator draws (:func:`drawn_instrument`: its diameter, length
    and markers in the scene's own instrument's materials); None: the scene's own instrument.

    ``tracker_process``: the trackers run in child processes
    (:class:`~echoguide.runtime.tracker_process.TrackerProcess`, started and warmed up
    with the loop), else in a thread (warmed up here). ``simulator_process``:
    the simulated scanner renders in a child process
    (:class:`~echoguide.runtime.scanner_process.ScannerProcess`, started here),
    else in the loop's acquisition thread. The loop's ``stop()`` closes it.
    """
    from echoguide.experiments.servo import PREDICTOR_LEAD_S, THESIS_CAM_STROKE_MM, TIP_OFFSET_US_MM
    from echoguide.robot.predict import make_predictor
    from echoguide.robot.servo import UltrasoundServo
    from echoguide.runtime.servo_loop import RealtimeServo
    from echoguide.runtime.simulated import simulated_devices
    from echoguide.runtime.tracker_process import warm_up_trackers
    from echoguide.sim.rigs import servo_heart_rig, servo_tank_rig
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    scene = SCENE_ALIASES.get(scene, scene)
    if scene == "beating-heart":
        rig_factory = functools.partial(servo_heart_rig, bpm=bpm, seed=seed)
    elif scene == "servo-tank":
        rig_factory = functools.partial(servo_tank_rig, bpm=bpm, seed=seed, cam_stroke_mm=THESIS_CAM_STROKE_MM,
                                        tip_offset_us_mm=TIP_OFFSET_US_MM)
    else:
        raise ValueError(f"unknown scene {scene!r}; choose from {', '.join(SCENES)} (or {', '.join(SCENE_ALIASES)})")
    if instrument is not None:
        rig_factory = functools.partial(_rig_drawing, rig_factory, instrument)
    rig = rig_factory()
    devices = simulated_devices(rig, imaging_delay_s=imaging_delay_s,
                                rig_factory=rig_factory if simulator_process else None)
    pred = None if predictor == "none" else make_predictor(predictor)
    ctl, lead = None, PREDICTOR_LEAD_S
    if pred is not None:  # the predicted trajectory through the robot's identified dynamics (issue 18)
        from echoguide.robot.feedforward import FEEDFORWARD_LEAD_S, FeedForwardController

        ctl, lead = FeedForwardController(), FEEDFORWARD_LEAD_S
    servo = UltrasoundServo(devices.robot.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm, predictor=pred,
                            lead_s=lead if pred is not None else 0.0, controller=ctl)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument if instrument is None
                                                               else instrument))
    ttrack = TargetTracker()
    try:
        first = devices.source.prepare()  # starts the scanner process (simulator_process)
        if not tracker_process:  # the tracker processes warm up their own copies
            warm_up_trackers(itrack, ttrack, first)
    except BaseException:
        devices.source.close()
        raise
    return RealtimeServo(devices.source, devices.robot, devices.ekg, servo=servo, instrument_tracker=itrack,
                         target_tracker=ttrack, monitor=devices.monitor, on_volume=on_volume, on_state=on_state,
                         tracker_process=tracker_process, warm_up=first)


def drawn_instrument(description, like=None):
    """The simulator's instrument for an instrument description: its geometry in ``like``'s materials.

    ``like``: the scene's own :class:`~echoguide.sim.Instrument` (its surface and marker materials
    are kept); None: the simulator's defaults. Raises ValueError where the simulator cannot draw
    the description (a diameter outside [1, 12] mm).
    """
    from echoguide.sim import Instrument

    kw = {} if like is None else {"material": like.material, "marker_material": like.marker_material}
    return Instrument.from_description(description, **kw)


def _rig_drawing(rig_factory, description):
    """``rig_factory()`` with the scene drawing ``description`` (picklable with its arguments)."""
    rig = rig_factory()
    rig.scene.instrument = drawn_instrument(description, rig.scene.instrument)
    return rig


def kernels_cached() -> bool:
    """Whether numba has compiled the simulator's and the trackers' kernels before (its on-disk cache).

    A first run compiles them (30-60 s); later runs load them. Each kernel module counts as cached
    when any of its kernels has an on-disk index. Unknown (another numba layout): True.
    """
    try:
        from numba.core.registry import CPUDispatcher

        for name in _KERNEL_MODULES:
            mod = importlib.import_module(name)
            paths = [d._cache._cache_file._index_path for d in vars(mod).values()
                     if isinstance(d, CPUDispatcher) and hasattr(getattr(d, "_cache", None), "_cache_file")]
            if paths and not any(os.path.exists(p) for p in paths):
                return False
    except Exception:  # pragma: no cover - numba internals moved: say nothing rather than something wrong
        return True
    return True


def _build_tracking(source_spec: str, on_volume=None, on_state=None, tracker_process: bool = True, status=None,
                    instrument=None):
    from echoguide.instruments import load_instrument
    from echoguide.runtime.tracking_loop import RealtimeTracking
    from echoguide.stream.sources import connection_status, open_source, waiting_line
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    if not source_spec.startswith("igtl://"):
        raise ValueError(f"--source must be igtl://HOST:PORT or igtl://:PORT?listen, got {source_spec!r}")
    source = open_source(source_spec, **({} if status is None else connection_status(source_spec, status)))
    if status is not None and waiting_line(source):
        status(waiting_line(source))
    itrack = InstrumentTracker(InstrumentModel.from_instrument(load_instrument("anchor-driver") if instrument is None
                                                               else instrument))
    ttrack = TargetTracker()
    return RealtimeTracking(source, instrument_tracker=itrack, target_tracker=ttrack, on_volume=on_volume,
                            on_state=on_state, tracker_process=tracker_process)


def _build_outside_servo(source_spec: str, robot_spec: str, *, port_calibration, ekg_spec=None,
                         tip_offset_mm=(0.0, 0.0, 5.0), predictor: str = "none", on_volume=None, on_state=None,
                         tracker_process: bool = True, status=None, instrument=None):
    """RealtimeServo on outside devices: volumes, a position-commanded robot and an EKG, none simulated here."""
    from echoguide.devices.port_calibration import load_port_calibration
    from echoguide.robot.predict import make_predictor
    from echoguide.robot.servo import UltrasoundServo
    from echoguide.runtime.servo_loop import RealtimeServo
    from echoguide.stream.robot_bridge import IgtlRobot, parse_robot_spec
    from echoguide.stream.sources import connection_status, open_source, waiting_line
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    if not source_spec.startswith("igtl://"):
        raise ValueError(f"--source must be igtl://HOST:PORT or igtl://:PORT?listen, got {source_spec!r}")
    if port_calibration is None:
        raise ValueError("--robot needs --port-calibration FILE (the robot's measured port geometry)")
    kin = load_port_calibration(port_calibration)
    host, port = parse_robot_spec(robot_spec)
    if not tracker_process:  # compiled here, not on the first volume with the robot link open (GIL held)
        from echoguide.track.kernels import compile_kernels

        compile_kernels()
    ekg = source = None
    try:
        if ekg_spec is not None:
            from echoguide.lsl import LslEkgSource, parse_lsl_spec

            name = parse_lsl_spec(ekg_spec)
            if status is not None:
                status(f"looking for the LSL stream {name!r}...")
            ekg = LslEkgSource(name)
        source = open_source(source_spec, **({} if status is None else connection_status(source_spec, status)))
        if status is not None and waiting_line(source):
            status(waiting_line(source))
        robot = IgtlRobot(host, port, kinematics=kin)
    except BaseException:
        for device in (ekg, source):
            if device is not None:
                device.close()
        raise
    pred = None if predictor == "none" else make_predictor(predictor)
    from echoguide.experiments.servo import PREDICTOR_LEAD_S

    servo = UltrasoundServo(kin, tip_offset_us_mm=tip_offset_mm, predictor=pred,
                            lead_s=PREDICTOR_LEAD_S if pred is not None else 0.0)
    from echoguide.instruments import load_instrument

    itrack = InstrumentTracker(InstrumentModel.from_instrument(load_instrument("anchor-driver") if instrument is None
                                                               else instrument))
    return RealtimeServo(source, robot, ekg, servo=servo, instrument_tracker=itrack, target_tracker=TargetTracker(),
                         on_volume=on_volume, on_state=on_state, tracker_process=tracker_process)


def _line(m: dict, t_s: float) -> str:
    def f(v, fmt):
        return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)
    tip = "" if m.get("tip_error_rms_mm") is None else f" | tip error {f(m['tip_error_rms_mm'], '.2f')} mm RMS"
    recv = m.get("receive_to_pose_ms") or {}
    return (f"t {t_s:6.1f} s | volumes {m['frames']:5d} ({f(m.get('volume_rate_hz'), '.1f')}/s) | "
            f"acquisition->pose {f(m['latency_ms_median'], '.0f')} ms median, {f(m['latency_ms_p99'], '.0f')} p99"
            f" | received->pose {f(recv.get('median'), '.1f')} / {f(recv.get('p99'), '.1f')} ms"
            f"{tip} | skipped {max(m['dropped_volumes'].values(), default=0)}"
            + (f" | untrackable {m['frames_untrackable']}" if m.get("frames_untrackable") else "")
            + (" | BELOW REAL TIME" if m.get("degraded") else ""))


def _real_time_hint(m: dict) -> str | None:
    """One line for a user whose system refused the real-time policy (None where it was granted or not asked)."""
    if m.get("control_real_time") is not False:
        return None
    return ("echoguide demo: Linux did not permit SCHED_FIFO, so the control loop and the trackers run at the "
            "normal priority (on a 2-core VM the receive-to-pose p99 was up to 1.6x higher); run as root, grant "
            "CAP_SYS_NICE or raise `ulimit -r` to 10 for real-time scheduling")


def run_demo(*, scene: str = "beating-heart", source: str | None = None, host: str = "127.0.0.1", port: int = 8000,
             bpm: float = 60.0, seed: int = 0, predictor: str = "ekg-fourier", imaging_delay_s: float = 0.030,
             duration_s: float | None = None, headless: bool = False, report_dir=None,
             print_metrics: bool = True, stop_event: threading.Event | None = None,
             on_started=None, tracker_process: bool = True, simulator_process: bool = True,
             until=None, status=None, warn=None, health_limits=None, out=None, instrument=None,
             robot: str | None = None, ekg: str | None = None, port_calibration=None,
             tip_offset_mm=(0.0, 0.0, 5.0)) -> dict:
    """Run until ``duration_s`` passes, ``stop_event`` is set, ``until`` holds or Ctrl-C; returns the final metrics.

    ``until(metrics) -> bool``: checked once a second on the live metrics (the dict the status line
    shows); the run stops as soon as it returns True. With ``duration_s`` as a bound, it lets a caller
    run "until registered and 40 volumes in", however fast the machine is.

    ``instrument``: an instrument description (:func:`echoguide.instruments.load_instrument`) for the
    trackers and, on the built-in simulator, what it draws (:func:`build_demo`); None: the scene's
    own instrument, or the shipped anchor driver with ``source``.

    ``tracker_process``: the trackers run in child processes (default) or in a thread.
    ``simulator_process``: the built-in simulator renders in a child process (default) or in a thread.

    ``robot`` (``igtl://HOST:PORT``, with ``source`` and ``port_calibration``, a JSON file read by
    :func:`~echoguide.devices.load_port_calibration`) closes the loop on outside devices; ``ekg``
    (``lsl://NAME``) adds an EKG over Lab Streaming Layer; ``tip_offset_mm``: the tip's desired
    position relative to the target, us frame (mm).

    ``report_dir``: also write the HTML report there (:func:`echoguide.report.write_run_report`).
    ``on_started(url)``: called once the viewer serves (url None when headless).
    ``status(text)``: status lines for the waits (compiling the kernels on a first run, connecting to
    or waiting for an OpenIGTLink sender); None: none. ``out``: where the viewer's URL, the live
    lines (``print_metrics``) and the stop notice go (default: stdout; the CLI's ``--json`` sends them
    to stderr, so that stdout holds the JSON object only).

    Real-time health (:mod:`echoguide.health`, limits ``health_limits``, default
    :class:`~echoguide.health.HealthLimits`): once a second the last seconds are judged
    (volumes/s against the source's rate, volumes the trackers skipped, late control steps,
    robot watchdog trips); ``warn(text)`` gets a line when the run falls below real time, when the
    reasons change and when it recovers. The live metrics carry ``degraded``; the returned ones
    (and the report) ``degraded``, ``degraded_reasons``, ``degraded_s`` and ``health_limits``.
    """
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be positive, got {duration_s}")
    scene = SCENE_ALIASES.get(scene, scene)
    hub = server = None
    if not headless:
        from echoguide.web.hub import LiveHub
        from echoguide.web.server import WebServer

        hub = LiveHub()

    def on_volume(volume, truth, acquired_unix_s):
        if hub is not None:
            hub.publish_volume(volume, frame_index=None if truth is None else int(truth.frame_index),
                               acquired_unix_s=acquired_unix_s)

    def on_state(state):
        if hub is not None:
            hub.publish_state(state)

    if status is not None and not kernels_cached():
        status("compiling kernels (first run only; 30-60 s)...")
    if robot is not None or ekg is not None:
        if robot is None or source is None:
            raise ValueError("--robot needs --source (the volumes that show its instrument); --ekg needs --robot")
        loop = _build_outside_servo(source, robot, ekg_spec=ekg, port_calibration=port_calibration,
                                    tip_offset_mm=tip_offset_mm, predictor=predictor, on_volume=on_volume,
                                    on_state=on_state, tracker_process=tracker_process, status=status,
                                    instrument=instrument)
    elif source is not None:
        loop = _build_tracking(source, on_volume=on_volume, on_state=on_state, tracker_process=tracker_process,
                               status=status, instrument=instrument)
    else:
        loop = build_demo(scene=scene, bpm=bpm, seed=seed, predictor=predictor, imaging_delay_s=imaging_delay_s,
                          on_volume=on_volume, on_state=on_state, tracker_process=tracker_process,
                          simulator_process=simulator_process, instrument=instrument)
    health = _health_monitor(loop, tracking=source is not None, limits=health_limits)
    stop_event = stop_event or threading.Event()
    t0 = time.monotonic()
    try:
        if hub is not None:
            server = WebServer(hub, host=host, port=port)
            server.start()
            print(f"echoguide demo: viewer at {server.url}  (Ctrl-C to stop)", file=out, flush=True)
        if on_started is not None:
            on_started(None if server is None else server.url)
        loop.start()
        t0 = time.monotonic()
        health.update(_health_sample(loop, 0.0, {"control_overruns": 0, "robot_watchdog_trips": 0}))  # all at 0
        last_frames, last_t = 0, t0
        hinted = False
        while not stop_event.is_set():
            left = 1.0 if duration_s is None else min(1.0, duration_s - (time.monotonic() - t0))
            if left > 0 and stop_event.wait(left):
                break
            now = time.monotonic()
            m = _metrics(loop)
            m["volume_rate_hz"] = (m["frames"] - last_frames) / max(1e-9, now - last_t)
            last_frames, last_t = m["frames"], now
            change = health.update(_health_sample(loop, now - t0, m))
            m["degraded"] = bool(health.current is not None and health.current.degraded)
            m["degraded_reasons"] = list(health.current.reasons) if m["degraded"] else []
            if change is not None and warn is not None:
                warn(change)
            if hub is not None:
                hub.publish_metrics(m)
            if print_metrics:
                if not hinted:  # once, with the first line (the control thread has asked by then)
                    hinted = True
                    hint = _real_time_hint(m)
                    if hint:
                        print(hint, file=out, flush=True)
                print(_line(m, now - t0), file=out, flush=True)
            if loop.failed is not None:
                raise RuntimeError(f"pipeline thread failed: {loop.failed!r}")
            if duration_s is not None and now - t0 >= duration_s - 1e-3:
                break
            if until is not None and until(m):
                break
    except KeyboardInterrupt:
        print("\nechoguide demo: stopping", file=out, flush=True)
    finally:
        loop.stop()
        if server is not None:
            server.stop()
    m = _metrics(loop)
    m["duration_s"] = time.monotonic() - t0
    health.update(_health_sample(loop, m["duration_s"], m))
    m.update(health.summary())
    m["settle_s"] = SETTLE_S  # tip_error_*_all count from here on (registration and approach left out)
    m["frames_dropped"] = int(max(m.pop("dropped_volumes").values(), default=0))  # skipped by a tracker
    m = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in m.items()}
    if source is None and scene == "beating-heart":
        m["heart"] = heart_figures(loop.traces(), bpm=bpm, settle_s=SETTLE_S)
    if report_dir is not None:
        from echoguide.report import write_run_report

        settings = {"scene": scene if source is None else None, "source": source or "built-in simulator",
                    "bpm": bpm if source is None else None, "seed": seed,
                    "predictor": predictor if source is None else None,
                    "imaging_delay_ms": 1e3 * imaging_delay_s if source is None else None,
                    "duration_s": duration_s, "viewer": not headless,
                    "instrument": None if instrument is None else instrument.name}
        paths = write_run_report(report_dir, m, loop.traces(), settings=settings, settle_s=SETTLE_S,
                                 title="echoguide demo run")
        m["report"] = paths["html"]
    return m


def heart_figures(traces, *, bpm: float, settle_s: float) -> dict | None:
    """The beating heart's figures of a run, as ``echoguide experiment servo --scene heart`` reports them.

    ``traces``: :meth:`RealtimeServo.traces` with a truth monitor (``t_s``,
    ``error_mm``, ``tip_axis_mm``, ``target_axis_mm``). Returns ``bpm``,
    ``tip_rms_mm`` and ``tip_max_mm`` (3-D tip error from ``settle_s`` on),
    ``lag_ms`` (the tip's motion behind the target's along its axis, by
    cross-correlation within 0.45 beat), ``window_s`` and ``thesis`` (the
    thesis' servo figures at that rate, without prediction; None where it
    gives none); None with too short a trace, or without a truth monitor.
    """
    from echoguide.experiments._output import thesis_figures
    from echoguide.pipeline import lag_by_xcorr_s

    if not all(k in traces for k in ("t_s", "error_mm", "tip_axis_mm", "target_axis_mm")):
        return None  # no truth monitor
    t = np.asarray(traces["t_s"], dtype=float)
    m = t >= settle_s
    if np.count_nonzero(m) < 20:
        return None
    t, err = t[m], np.asarray(traces["error_mm"], dtype=float)[m]
    dt = float(np.median(np.diff(t)))
    lag = lag_by_xcorr_s(np.asarray(traces["target_axis_mm"], dtype=float)[m],
                         np.asarray(traces["tip_axis_mm"], dtype=float)[m], dt, max_lag_s=min(0.5, 0.45 * 60.0 / bpm))
    thesis = thesis_figures("robot_servo")["by_bpm"].get(f"{bpm:g}")
    return {"bpm": float(bpm), "tip_rms_mm": float(np.sqrt(np.mean(err ** 2))), "tip_max_mm": float(err.max()),
            "lag_ms": 1e3 * lag, "window_s": [float(t[0]), float(t[-1])], "thesis": thesis}


def _metrics(loop) -> dict:
    return loop.metrics(settle_s=SETTLE_S)


def _health_monitor(loop, *, tracking: bool, limits=None):
    """The run's :class:`~echoguide.health.HealthMonitor`: the simulated scanner's nominal rate and the
    control rate for the servo; for an outside sender, the rate its volumes arrive at (no control loop)."""
    from echoguide.health import HealthLimits, HealthMonitor

    # the servo's volume source states its nominal rate (VolumeSource.rate_hz) and the loop its control rate
    rate_hz = None if tracking else getattr(getattr(loop, "source", None), "rate_hz", None)
    control_hz = None if tracking else getattr(loop, "control_hz", None)
    return HealthMonitor(rate_hz=rate_hz, control_hz=control_hz,
                         limits=limits if limits is not None else HealthLimits())


def _health_sample(loop, t_s: float, metrics: dict):
    from echoguide.health import LoopSample

    source = getattr(loop, "source", None)  # RealtimeTracking's sender; the servo's simulator is paced
    arrived = getattr(source, "received", None)
    if arrived is not None:  # what the trackers could have had: less the untrackable images the loop set aside
        set_aside = int(metrics.get("frames_untrackable") or 0) - int(getattr(source, "invalid", 0))
        arrived -= max(0, set_aside)  # (the source's invalid ones never counted as received)
    return LoopSample.from_metrics(t_s, metrics, arrived=arrived)
