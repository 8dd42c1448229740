"""The viewer on its own: the beating-heart simulator streamed into a :class:`LiveHub` in real time.

This is the standalone way to see the viewer working (and what the browser
tests use): the simulated volumes and their *ground truth* overlays (the
instrument tip and axis, the target pose; status ``"truth"``), at the probe's
rate (25 Hz), with no trackers or robot in the loop. The closed loop lives in
:mod:`echoguide.pipeline`; it publishes into the same hub.

    python -m echoguide.web --source sim            # then open the printed URL

or from Python::

    from echoguide.web import serve_simulation
    serve_simulation(port=8000, duration_s=60)
"""

from __future__ import annotations

import collections
import logging
import math
import sys
import threading
import time

import numpy as np

from echoguide.web.hub import LiveHub

logger = logging.getLogger(__name__)

__all__ = ["SimulationFeed", "serve_simulation", "state_from_truth"]


def state_from_truth(truth, *, acquired_unix_s=None, port_mm=None, latency_s=None) -> dict:
    """A hub state dict (schema: :mod:`echoguide.web.hub`) from a simulator ``FrameTruth``.

    The ground truth stands in for the trackers: instrument and target status
    are ``"truth"`` where present, ``"absent"`` where the scene has none.
    """
    def vec(v):
        return None if v is None else [float(x) for x in np.asarray(v, dtype=float).reshape(3)]

    tip, d = vec(truth.instrument_tip_mm), vec(truth.instrument_direction)
    pos = vec(truth.target_position_mm)
    state = {
        "frame_index": int(truth.frame_index), "t_s": float(truth.t_s), "source": f"simulation:{truth.scene}",
        "cardiac_phase": truth.cardiac_phase,
        "instrument": {"tip_mm": tip, "direction": d, "status": "truth" if tip is not None else "absent"},
        "target": {"position_mm": pos, "normal": vec(truth.target_normal),
                   "direction1": vec(truth.target_direction1), "direction2": vec(truth.target_direction2),
                   "status": "truth" if pos is not None else "absent"},
        "robot": {"port_mm": vec(port_mm), "tip_mm": None, "error_mm": None,
                  "status": "not connected (simulation feed)"},
        "truth": {"instrument_tip_mm": tip, "instrument_direction": d, "target_position_mm": pos},
    }
    if acquired_unix_s is not None:
        state["acquired_unix_s"] = float(acquired_unix_s)
    if latency_s:
        state["latency_s"] = {k: float(v) for k, v in latency_s.items()}
    return state


class SimulationFeed:
    """Render a simulated scene in real time and publish volumes, truth states and metrics to a hub.

    Parameters
    ----------
    hub : LiveHub
    scene : str or Scene
        A scene name for :func:`echoguide.sim.make_scene` (default ``"beating-heart"``) or a Scene.
    seed : int
        Simulator seed (ignored for a Scene object).
    rate_hz : float, optional
        Volume rate (default: the probe's, 25 Hz for the thesis probe).
    n_frames : int, optional
        Stop after this many volumes (default: until :meth:`stop`).
    port_mm : (3,) array_like, optional
        A robot port position to show (us frame); the feed has no robot, so default none.

    Notes
    -----
    Pacing is by the wall clock: volume ``n`` is due at ``t0 + n / rate``; if
    rendering falls more than a volume behind, due volumes are dropped (and
    counted) rather than delivered late. The scene time wraps around at the end
    of the scene's generated rhythm (``scene_duration_s``).
    """

    def __init__(self, hub: LiveHub, *, scene="beating-heart", seed: int = 0, rate_hz: float | None = None,
                 n_frames: int | None = None, port_mm=None, scene_duration_s: float = 300.0) -> None:
        from echoguide.sim import Scene, make_scene

        if not isinstance(hub, LiveHub):
            raise TypeError(f"hub must be a LiveHub, got {type(hub).__name__}")
        if isinstance(scene, str):
            kw = {"seed": int(seed)}
            if scene == "beating-heart":
                kw["duration_s"] = float(scene_duration_s)
            scene = make_scene(scene, **kw)
        elif not isinstance(scene, Scene):
            raise TypeError(f"scene must be a scene name or a Scene, got {type(scene).__name__}")
        self.scene = scene
        self.rate_hz = float(rate_hz if rate_hz is not None else scene.probe.rate_hz)
        if not (math.isfinite(self.rate_hz) and 0.1 <= self.rate_hz <= 200.0):
            raise ValueError(f"rate_hz must be in [0.1, 200], got {self.rate_hz}")
        if n_frames is not None and (isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 0):
            raise ValueError(f"n_frames must be a non-negative int or None, got {n_frames!r}")
        self.n_frames = None if n_frames is None else int(n_frames)
        self.port_mm = None if port_mm is None else np.asarray(port_mm, dtype=float).reshape(3)
        rhythm = getattr(scene, "rhythm", None)
        self._wrap_s = float(rhythm.r_peaks_s[-1] - 1.0) if rhythm is not None else math.inf
        self.hub = hub
        self._stop = threading.Event()
        self._thread = None
        self.error = None
        self.frames_published = 0
        self.frames_dropped = 0
        self._latency = collections.deque(maxlen=250)
        self._times = collections.deque(maxlen=50)
        self.done = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> SimulationFeed:
        if self._thread is not None:
            raise RuntimeError("SimulationFeed.start() called twice")
        self._thread = threading.Thread(target=self._run, name="echoguide-sim-feed", daemon=True)
        self._thread.start()
        return self

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Stop after the volume being rendered (bounded by ``timeout_s``). Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("simulation feed did not stop within %.1f s", timeout_s)

    def __enter__(self):
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def metrics(self) -> dict:
        """Volume rate, simulation latency percentiles (acquired -> published), counts."""
        lat = list(self._latency)
        times = list(self._times)
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else None
        pct = None
        if lat:
            p50, p95, p99 = np.percentile(1e3 * np.asarray(lat), [50, 95, 99])
            pct = {"p50": float(p50), "p95": float(p95), "p99": float(p99)}
        return {"source": f"simulation:{self.scene.name}", "volume_rate_hz": rate, "nominal_rate_hz": self.rate_hz,
                "latency_ms": pct, "latency_stage": "acquired -> published (simulation)",
                "volumes": self.frames_published, "dropped": self.frames_dropped, "tracking": "ground truth",
                "robot_error_mm": None}

    def _run(self):
        try:
            t0 = time.time()
            n = 0
            while not self._stop.is_set() and (self.n_frames is None or n < self.n_frames):
                due = t0 + n / self.rate_hz
                delay = due - time.time()
                if delay > 0 and self._stop.wait(delay):
                    break
                late = time.time() - due
                if late > 1.0 / self.rate_hz:  # more than a volume behind: skip to the newest due volume
                    skip = int(late * self.rate_hz)
                    self.frames_dropped += skip
                    n += skip
                    due = t0 + n / self.rate_hz
                t_s = (n / self.rate_hz) % self._wrap_s
                sim = self.scene.simulate(t_s, n)
                published = time.time()
                self.hub.publish_volume(sim.volume, frame_index=n, acquired_unix_s=due)
                lat = published - due
                self.hub.publish_state(state_from_truth(sim.truth, acquired_unix_s=due, port_mm=self.port_mm,
                                                        latency_s={"acquired_to_published": lat}))
                self._latency.append(lat)
                self._times.append(published)
                self.frames_published += 1
                if self.frames_published % 5 == 1:
                    self.hub.publish_metrics(self.metrics())
                n += 1
        except Exception as exc:  # surfaced through .error and the log; the server keeps running
            self.error = exc
            logger.exception("simulation feed failed")
        finally:
            self.done.set()


def serve_simulation(*, host: str = "127.0.0.1", port: int = 8000, scene: str = "beating-heart", seed: int = 0,
                     duration_s: float | None = None, print_metrics: bool = True, stream=None,
                     stop_event: threading.Event | None = None) -> dict:
    """Serve the viewer with the simulator streaming into it, until Ctrl-C, ``duration_s`` or ``stop_event``.

    Prints the viewer's URL and (with ``print_metrics``) a metrics line about
    once a second to ``stream`` (default stderr). Returns the final status
    document (as ``GET /api/status``).
    """
    from echoguide.web.server import WebServer

    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    out = stream if stream is not None else sys.stderr
    stop_event = stop_event if stop_event is not None else threading.Event()
    hub = LiveHub()
    feed = SimulationFeed(hub, scene=scene, seed=seed)
    with WebServer(hub, host=host, port=port) as server:
        print(f"echoguide viewer: {server.url}  (Ctrl-C to stop)", file=out, flush=True)
        feed.start()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not stop_event.is_set() and not feed.done.is_set():
                wait = 1.0 if t_end is None else min(1.0, t_end - time.monotonic())
                if wait <= 0 or stop_event.wait(wait):
                    break
                if print_metrics:
                    print(_metrics_line(server.status()), file=out, flush=True)
        except KeyboardInterrupt:
            print("stopping...", file=out, flush=True)
        finally:
            feed.stop()
        status = server.status()
    if feed.error is not None:
        raise RuntimeError(f"simulation feed failed: {feed.error!r}") from feed.error
    return status


def _metrics_line(status: dict) -> str:
    hub, m, v = status["hub"], status["metrics"], status["viewer"]

    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    lat = m.get("latency_ms") or {}
    disp = v.get("display_latency_ms") or {}
    n_clients = sum(1 for c in status["server"]["clients"] if c["kind"] == "volumes")
    return (f"volumes {hub['volumes_published']:6d}  rate {num(hub['volume_rate_hz'], '5.1f')} Hz  "
            f"sim latency p50/p95 {num(lat.get('p50'), '.0f')}/{num(lat.get('p95'), '.0f')} ms  "
            f"display latency p50/p95 {num(disp.get('p50'), '.0f')}/{num(disp.get('p95'), '.0f')} ms  "
            f"viewers {n_clients}  skipped {v['skipped']}")
