"""``echoguide demo``: the closed loop in real time on the built-in simulator, shown in the browser viewer.

The simulated chapter 4 tank (:func:`echoguide.pipeline.servo_tank_rig`): a
robot-held anchor driver through a port keeps its tip at a constant offset
from the X target on a cam moving like the mitral valve; volumes at 25 Hz
with the 30 ms imaging delay, both trackers in their own threads, the
registration filter, the EKG-aided motion predictor with feed-forward and the
1 kHz controller driving the simulated robot (:class:`echoguide.pipeline.RealtimeServo`).
The viewer (:mod:`echoguide.web`) shows the live volume in stereo with the
tracked instrument, target and port.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["build_demo", "run_demo"]


def build_demo(*, bpm: float = 60.0, seed: int = 0, predictor: str = "ekg-fourier", on_volume=None, on_state=None):
    """The real-time servo of the demo (not started)."""
    from echoguide.experiments.servo import PREDICTOR_LEAD_S, THESIS_CAM_STROKE_MM, TIP_OFFSET_US_MM
    from echoguide.pipeline import RealtimeServo, servo_tank_rig
    from echoguide.robot.predict import make_predictor
    from echoguide.robot.servo import UltrasoundServo
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    rig = servo_tank_rig(bpm=bpm, seed=seed, cam_stroke_mm=THESIS_CAM_STROKE_MM, tip_offset_us_mm=TIP_OFFSET_US_MM)
    pred = None if predictor == "none" else make_predictor(predictor)
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm, predictor=pred,
                            lead_s=PREDICTOR_LEAD_S if pred is not None else 0.0)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument))
    ttrack = TargetTracker()
    # compile / load the numba kernels before the clock starts
    v = rig.scene.simulate(0.0, 0).volume
    itrack.update(v)
    ttrack.update(v)
    itrack.reset()
    ttrack.reset()
    return RealtimeServo(rig, servo=servo, instrument_tracker=itrack, target_tracker=ttrack,
                         on_volume=on_volume, on_state=on_state)


def _line(m: dict, t_s: float) -> str:
    def f(v, fmt):
        return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)
    return (f"t {t_s:6.1f} s | volumes {m['frames']:5d} ({f(m.get('volume_rate_hz'), '.1f')}/s) | "
            f"acquisition->pose {f(m['latency_ms_median'], '.0f')} ms median, {f(m['latency_ms_p99'], '.0f')} p99 | "
            f"tip error {f(m['tip_error_rms_mm'], '.2f')} mm RMS | dropped {sum(m['dropped_volumes'].values())}")


def run_demo(*, host: str = "127.0.0.1", port: int = 8000, bpm: float = 60.0, seed: int = 0,
             predictor: str = "ekg-fourier", duration_s: float | None = None, headless: bool = False,
             print_metrics: bool = True, stop_event: threading.Event | None = None) -> dict:
    """Run until ``duration_s`` passes, ``stop_event`` is set or Ctrl-C; returns the final metrics."""
    hub = server = None
    if not headless:
        from echoguide.web.hub import LiveHub
        from echoguide.web.server import WebServer

        hub = LiveHub()

    def on_volume(volume, truth):
        if hub is not None:
            hub.publish_volume(volume, frame_index=None if truth is None else int(truth.frame_index))

    def on_state(state):
        if hub is not None:
            hub.publish_state(state)

    servo = build_demo(bpm=bpm, seed=seed, predictor=predictor, on_volume=on_volume, on_state=on_state)
    stop_event = stop_event or threading.Event()
    t0 = time.monotonic()
    try:
        if hub is not None:
            server = WebServer(hub, host=host, port=port)
            server.start()
            print(f"echoguide demo: viewer at {server.url}  (Ctrl-C to stop)", flush=True)
        servo.start()
        last_frames, last_t = 0, time.monotonic()
        while not stop_event.is_set():
            if stop_event.wait(1.0):
                break
            now = time.monotonic()
            m = servo.metrics()
            m["volume_rate_hz"] = (m["frames"] - last_frames) / max(1e-9, now - last_t)
            last_frames, last_t = m["frames"], now
            if hub is not None:
                hub.publish_metrics({k: v for k, v in m.items() if not isinstance(v, dict)})
            if print_metrics:
                print(_line(m, now - t0), flush=True)
            if servo.failed is not None:
                raise RuntimeError(f"pipeline thread failed: {servo.failed!r}")
            if duration_s is not None and now - t0 >= duration_s:
                break
    except KeyboardInterrupt:
        print("\nechoguide demo: stopping", flush=True)
    finally:
        servo.stop()
        if server is not None:
            server.stop()
    m = servo.metrics()
    m["duration_s"] = time.monotonic() - t0
    m["frames_dropped"] = int(sum(m.pop("dropped_volumes").values()))
    return {k: (float(v) if isinstance(v, (np.floating,)) else v) for k, v in m.items()}
