"""The servo pipeline in simulated time: volumes, two tracking workers, a 1 kHz control loop; its metrics.

Thesis section 4.2: volumes stream from the scanner (30 ms to produce and
transfer each), the instrument tracker and the target tracker run in their
own asynchronous threads (30 ms each), and a third thread runs the 1 kHz
robot control loop on their newest results. Two drivers run exactly that
structure around one :class:`~echoguide.robot.servo.UltrasoundServo`:

* :func:`simulate_servo` runs it in *simulated time*: a discrete-event loop
  on the 1 ms control grid. A volume is acquired every ``1 / rate_hz``,
  rendered with the instrument at the pose the simulated robot holds at that
  instant (so tracking sees the robot's own motion), handed to the workers
  ``imaging_delay_s`` later; each worker, when idle, takes the newest volume
  it has not seen (older ones are skipped, latest-value semantics) and
  publishes its result ``*_tracking_s`` after it started. The trackers are
  the real ones; only their duration is modelled (the thesis' 30 ms by
  default), so a run is deterministic for a seed: the same numbers every
  run, on any machine. Pass ``None`` for a tracking duration to use the
  measured compute time instead (then runs are no longer reproducible).
* :class:`echoguide.runtime.servo_loop.RealtimeServo` runs it in *real
  time* with threads, on the device interfaces (:mod:`echoguide.devices`),
  for the demo and the viewer. This module has no threads.

:func:`servo_metrics` and :func:`lag_by_xcorr_s` turn a simulated run into
the thesis' figures. The rigs live in :mod:`echoguide.sim.rigs` (the names
are re-exported here).

Every target result records where its latency went: ``acquired_s`` (the
volume's acquisition), ``received_s`` (handed to the trackers), ``tracked_s``
(result published) and the first control step that used it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.robot.servo import UltrasoundServo
from echoguide.sim.rigs import ServoRig, servo_heart_rig, servo_tank_rig
from echoguide.sim.robot import SimulatedPhantom

__all__ = ["PipelineTiming", "ServoRig", "servo_tank_rig", "servo_heart_rig", "ServoRun", "ServoMetrics",
           "simulate_servo", "servo_metrics", "lag_by_xcorr_s", "WORKSPACE_RADIUS_MM"]


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PipelineTiming:
    """Rates and latencies of the pipeline (s, Hz); defaults are the thesis' (section 4.3).

    ``instrument_tracking_s`` / ``target_tracking_s``: modelled duration of
    each tracker in simulated time; None uses the measured compute time.
    """

    rate_hz: float = 25.0
    imaging_delay_s: float = 0.030
    instrument_tracking_s: float | None = 0.030
    target_tracking_s: float | None = 0.030
    control_hz: float = 1000.0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "control_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        for name in ("imaging_delay_s", "instrument_tracking_s", "target_tracking_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 or None, got {v}")
        ratio = self.control_hz / self.rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"control_hz ({self.control_hz}) must be a multiple of rate_hz ({self.rate_hz})")


# --------------------------------------------------------------------------- simulated-time run


@dataclass(frozen=True)
class ServoRun:
    """Everything a simulated run logged. Times in s, positions in mm (robot frame unless ``_us``).

    Control-rate logs (shape (n,) or (n, 3)): ``t_s``, ``tip_mm`` (true tip),
    ``desired_tip_mm`` (true target plus offset), ``wrist_mm`` (true wrist),
    ``force_N``, ``tracking`` (controller mode was "tracking").
    Per-volume logs (shape (m,) or (m, 3)): ``volume_t_s``, ``target_us_mm``
    (tracked, NaN if lost), ``target_true_us_mm``, ``instrument_tip_us_mm`` (tracked, NaN if lost),
    ``instrument_tip_true_us_mm``, ``target_latency_s`` (acquisition to
    first use by the control loop, NaN if never used).
    ``registration_error_mm`` / ``registration_error_deg``: per volume, the
    estimate's error against the true ``robot_from_us`` (NaN before the first
    sample) at the field centre (0, 0, 48) mm and in rotation;
    ``registration_workspace_error_mm``: the largest error over the servo's
    workspace, the true target and the six points 20 mm from it along the us
    axes (a rotation error shows there even when the translation makes up for
    it at the shaft).
    """

    t_s: np.ndarray
    tip_mm: np.ndarray
    desired_tip_mm: np.ndarray
    wrist_mm: np.ndarray
    force_N: np.ndarray
    tracking: np.ndarray
    volume_t_s: np.ndarray
    target_us_mm: np.ndarray
    target_true_us_mm: np.ndarray
    instrument_tip_us_mm: np.ndarray
    instrument_tip_true_us_mm: np.ndarray
    target_latency_s: np.ndarray
    registration_error_mm: np.ndarray
    registration_error_deg: np.ndarray
    registration_workspace_error_mm: np.ndarray
    motion_axis_robot: np.ndarray
    timing: PipelineTiming
    tracking_compute_ms: dict


WORKSPACE_RADIUS_MM = 20.0
"""Half-size of the workspace over which :class:`ServoRun` measures the registration error."""


def _registration_error(est, T_true, target_us) -> tuple[float, float, float]:
    """(error at the field centre mm, rotation error deg, largest error over the workspace mm)."""
    if est is None:
        return math.nan, math.nan, math.nan
    T = est.robot_from_us
    p = np.array([0.0, 0.0, 48.0])
    d_mm = float(np.linalg.norm(geometry.apply_transform(T, p) - geometry.apply_transform(T_true, p)))
    pts = np.asarray(target_us, dtype=float) + WORKSPACE_RADIUS_MM * np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    diff = geometry.apply_transform(T, pts) - geometry.apply_transform(T_true, pts)
    ws_mm = float(np.linalg.norm(diff, axis=1).max())
    return d_mm, math.degrees(geometry.rotation_angle_rad(T[:3, :3], T_true[:3, :3])), ws_mm


class _Worker:
    """A tracking worker in simulated time: busy from start to start + duration."""

    def __init__(self, name: str, duration_s: float | None) -> None:
        self.name = name
        self.duration_s = duration_s
        self.last_volume = -1
        self.busy_until = -1
        self.pending = None  # (result, volume index, start step)
        self.compute_ms: list[float] = []


def simulate_servo(rig: ServoRig, duration_s: float, *, servo: UltrasoundServo, instrument_tracker,
                   target_tracker, robot: SimulatedPhantom | None = None,
                   timing: PipelineTiming = PipelineTiming(), ekg_delay_s: float = 0.0,
                   progress: bool = False) -> ServoRun:
    """Run the closed loop in simulated time; see the module docstring.

    Parameters
    ----------
    rig : ServoRig
    duration_s : float
        Length of the run (s, simulated).
    servo : UltrasoundServo
        Registration filter, controller and optional predictor.
    instrument_tracker, target_tracker : the trackers (``update(volume)``,
        ``update(volume, exclude=instrument_pose)``).
    robot : SimulatedPhantom, optional
        The plant; default a Phantom-like plant at ``rig.wrist0_mm``.
    timing : PipelineTiming
    ekg_delay_s : float
        Delay from an R-peak to its detection (forwarded to the predictor).
    progress : bool
        Show a tqdm progress bar.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    robot = robot if robot is not None else SimulatedPhantom(wrist_mm=rig.wrist0_mm)
    dt = 1.0 / timing.control_hz
    n = int(round(duration_s * timing.control_hz))
    period = int(round(timing.control_hz / timing.rate_hz))
    delay = int(round(timing.imaging_delay_s * timing.control_hz))
    workers = {"instrument": _Worker("instrument", timing.instrument_tracking_s),
               "target": _Worker("target", timing.target_tracking_s)}
    n_vol = (n + period - 1) // period

    t_log = np.arange(n) * dt
    tip = np.empty((n, 3))
    desired = np.empty((n, 3))
    wrist_true = np.empty((n, 3))
    wrist_read = np.empty((n, 3))
    force = np.empty((n, 3))
    tracking = np.zeros(n, dtype=bool)
    v_t = np.arange(n_vol) * period * dt
    tgt_us = np.full((n_vol, 3), np.nan)
    tgt_true = np.full((n_vol, 3), np.nan)
    ins_us = np.full((n_vol, 3), np.nan)
    ins_true = np.full((n_vol, 3), np.nan)
    latency = np.full(n_vol, np.nan)
    reg_mm = np.full(n_vol, np.nan)
    reg_deg = np.full(n_vol, np.nan)
    reg_ws = np.full(n_vol, np.nan)

    volumes: dict[int, object] = {}  # index -> Volume, only the newest few are kept
    acq_step: dict[int, int] = {}
    newest_instrument = None
    r_peaks = rig.r_peaks_s if rig.r_peaks_s is not None else np.empty(0)
    next_peak = int(np.searchsorted(r_peaks + ekg_delay_s, -1e-12))
    awaiting_use: int | None = None  # volume index of the newest target not yet used by control

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_vol, unit="vol", desc="servo", leave=False)
    for k in range(n):
        t = k * dt
        # --- acquisition: render with the instrument where the robot holds it now
        if k % period == 0:
            i = k // period
            rig.hold(rig.placement_for_wrist(robot.true_wrist_mm, t))
            sim = rig.scene.simulate(t, i)
            volumes[i] = sim.volume
            acq_step[i] = k
            for old in [j for j in volumes if j < i - 4]:
                del volumes[old], acq_step[old]
            tgt_true[i] = rig.target_center_us(t)
            ins_true[i] = sim.truth.instrument_tip_mm
            if bar is not None:
                bar.update(1)
        # --- workers: publish finished results, then start on the newest ready volume
        for w in workers.values():
            if w.pending is not None and k >= w.busy_until:
                result, vi, start = w.pending
                w.pending = None
                if w.name == "instrument":
                    newest_instrument = result
                    servo.add_instrument(result, wrist_read[acq_step[vi]] if vi in acq_step else robot.read().wrist_mm)
                    if result.found:
                        ins_us[vi] = result.tip_mm
                else:
                    servo.add_target(result, received_s=(acq_step.get(vi, start) + delay) * dt, tracked_s=t)
                    if result.found:
                        tgt_us[vi] = result.position_mm
                        awaiting_use = vi
                est = servo.registration_estimate
                reg_mm[vi], reg_deg[vi], reg_ws[vi] = _registration_error(est, rig.robot_from_us_at(vi * period * dt),
                                                                          tgt_true[vi])
        ready = [j for j in volumes if acq_step[j] + delay <= k]
        newest = max(ready) if ready else -1
        for w in workers.values():
            if w.pending is None and newest > w.last_volume:
                w.last_volume = newest
                c0 = time.perf_counter()
                if w.name == "instrument":
                    result = instrument_tracker.update(volumes[newest])
                else:
                    result = target_tracker.update(volumes[newest], exclude=newest_instrument)
                c_ms = 1e3 * (time.perf_counter() - c0)
                w.compute_ms.append(c_ms)
                dur = w.duration_s if w.duration_s is not None else c_ms / 1e3
                w.busy_until = k + max(1, int(math.ceil(dur * timing.control_hz - 1e-9)))
                w.pending = (result, newest, k)
        # --- EKG
        while next_peak < r_peaks.size and r_peaks[next_peak] + ekg_delay_s <= t:
            servo.observe_r_peak(float(r_peaks[next_peak]))
            next_peak += 1
        # --- the 1 kHz control step
        state = robot.read()
        wrist_read[k] = state.wrist_mm
        out = servo.command(t, state)
        robot.command_force(out.force_N)
        tracking[k] = out.mode == "tracking"
        if awaiting_use is not None and tracking[k]:
            latency[awaiting_use] = t - v_t[awaiting_use]
            awaiting_use = None
        force[k] = out.force_N
        wrist_true[k] = robot.true_wrist_mm
        tip[k] = rig.kinematics.tip_for_wrist(wrist_true[k])
        desired[k] = rig.desired_tip_robot(t)
        robot.advance(dt)
    if bar is not None:
        bar.close()
    axis = geometry.apply_rotation(rig.robot_from_us_at(0.0), rig.motion_axis_us)
    compute = {name: {"median_ms": round(float(np.median(w.compute_ms)), 3) if w.compute_ms else None,
                      "p99_ms": round(float(np.percentile(w.compute_ms, 99)), 3) if w.compute_ms else None,
                      "runs": len(w.compute_ms)} for name, w in workers.items()}
    return ServoRun(t_log, tip, desired, wrist_true, force, tracking, v_t, tgt_us, tgt_true, ins_us, ins_true,
                    latency, reg_mm, reg_deg, reg_ws, axis, timing, compute)


# --------------------------------------------------------------------------- metrics


def lag_by_xcorr_s(reference, delayed, dt_s: float, *, max_lag_s: float = 0.5) -> float:
    """Delay of ``delayed`` behind ``reference`` (s) at the peak of their cross-correlation.

    Both are 1-D signals on the same uniform grid; means are removed. The
    correlation coefficient is computed on the overlap at each lag and its
    peak refined by a parabola through its neighbours. A positive result
    means ``delayed`` lags.
    """
    a = np.asarray(reference, dtype=float)
    b = np.asarray(delayed, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError("reference and delayed must be 1-D arrays of the same length")
    max_lag = int(min(round(max_lag_s / dt_s), a.size // 2))
    a = a - a.mean()
    b = b - b.mean()
    lags = np.arange(-max_lag, max_lag + 1)
    c = np.empty(lags.size)
    for j, L in enumerate(lags):
        if L >= 0:
            x, y = a[: a.size - L], b[L:]
        else:
            x, y = a[-L:], b[: b.size + L]
        c[j] = float(np.dot(x, y)) / max(1e-300, math.sqrt(float(np.dot(x, x)) * float(np.dot(y, y))))
    j = int(np.argmax(c))
    frac = 0.0
    if 0 < j < c.size - 1:
        den = c[j - 1] - 2 * c[j] + c[j + 1]
        if den < 0:
            frac = 0.5 * (c[j - 1] - c[j + 1]) / den
    return float((lags[j] + frac) * dt_s)


@dataclass(frozen=True)
class ServoMetrics:
    """Figures of one run over its evaluation window (mm, ms)."""

    rms_mm: float
    max_mm: float
    lag_ms: float
    target_rms_mm: float
    target_max_mm: float
    target_tracked_fraction: float
    instrument_tracked_fraction: float
    tracking_fraction: float
    latency_ms_median: float
    latency_ms_p99: float
    registration_error_mm: float
    registration_error_deg: float
    registration_workspace_error_mm: float
    rms_1d_mm: float
    window_s: tuple[float, float]

    def as_dict(self) -> dict:
        def r(v):
            return None if isinstance(v, float) and not math.isfinite(v) else (round(v, 4) if isinstance(v, float) else v)
        return {k: (r(v) if not isinstance(v, tuple) else [r(x) for x in v]) for k, v in self.__dict__.items()}


def servo_metrics(run: ServoRun, *, start_s: float, end_s: float | None = None,
                  max_lag_s: float = 0.5) -> ServoMetrics:
    """Tip-to-target error (true tip vs true target plus offset, 3-D norm), lag and tracking figures.

    ``lag_ms``: the delay of the tip's motion along the target's axis of travel
    behind the target's, by cross-correlation, searched within ``max_lag_s``
    (keep it under half a motion period: the correlation of periodic motion
    peaks again one period away). ``target_*``: the tracked
    target against the true target at the acquisition time of its volume
    (the tracker's own accuracy; the 60 ms delay shows in the lag instead).
    """
    end_s = run.t_s[-1] + 1e-9 if end_s is None else end_s
    m = (run.t_s >= start_s) & (run.t_s <= end_s)
    if m.sum() < 10:
        raise ValueError(f"evaluation window [{start_s}, {end_s}] s holds too few samples")
    e = run.tip_mm[m] - run.desired_tip_mm[m]
    en = np.linalg.norm(e, axis=1)
    axis = run.motion_axis_robot
    dt = 1.0 / run.timing.control_hz
    lag = lag_by_xcorr_s(run.desired_tip_mm[m] @ axis, run.tip_mm[m] @ axis, dt, max_lag_s=max_lag_s)
    vm = (run.volume_t_s >= start_s) & (run.volume_t_s <= end_s)
    te = np.linalg.norm(run.target_us_mm[vm] - run.target_true_us_mm[vm], axis=1)
    tf = np.isfinite(te)
    lat = run.target_latency_s[vm]
    lat = lat[np.isfinite(lat)]
    inst = np.isfinite(run.instrument_tip_us_mm[vm, 0])
    rm = run.registration_error_mm[vm]
    rd = run.registration_error_deg[vm]
    rw = run.registration_workspace_error_mm[vm]
    return ServoMetrics(
        rms_mm=float(np.sqrt(np.mean(en ** 2))), max_mm=float(en.max()), lag_ms=1e3 * lag,
        target_rms_mm=float(np.sqrt(np.mean(te[tf] ** 2))) if tf.any() else math.nan,
        target_max_mm=float(te[tf].max()) if tf.any() else math.nan,
        target_tracked_fraction=float(tf.mean()) if tf.size else math.nan,
        instrument_tracked_fraction=float(inst.mean()) if inst.size else math.nan,
        tracking_fraction=float(run.tracking[m].mean()),
        latency_ms_median=1e3 * float(np.median(lat)) if lat.size else math.nan,
        latency_ms_p99=1e3 * float(np.percentile(lat, 99)) if lat.size else math.nan,
        registration_error_mm=float(np.nanmax(rm)) if np.isfinite(rm).any() else math.nan,
        registration_error_deg=float(np.nanmax(rd)) if np.isfinite(rd).any() else math.nan,
        registration_workspace_error_mm=float(np.nanmax(rw)) if np.isfinite(rw).any() else math.nan,
        rms_1d_mm=float(np.sqrt(np.mean((e @ axis) ** 2))),
        window_s=(float(start_s), float(min(end_s, run.t_s[-1]))))
