"""The servo pipeline with the thesis' structure: volumes, two tracking workers, a 1 kHz control loop.

Thesis section 4.2: volumes stream from the scanner (30 ms to produce and
transfer each), the instrument tracker and the target tracker run in their
own asynchronous threads (30 ms each), and a third thread runs the 1 kHz
robot control loop on their newest results. Both drivers here run exactly
that structure around one :class:`~echoguide.robot.servo.UltrasoundServo`:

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
* :class:`RealtimeServo` runs it in *real time* with threads (see its
  docstring), for the demo and the viewer.

Every target result records where its latency went: ``acquired_s`` (the
volume's acquisition), ``received_s`` (handed to the trackers), ``tracked_s``
(result published) and the first control step that used it.
"""

from __future__ import annotations

import collections
import gc
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from echoguide import _scheduling as scheduling
from echoguide import geometry
from echoguide.robot.kinematics import PortKinematics
from echoguide.robot.plant import Robot, SimulatedPhantom
from echoguide.robot.servo import UltrasoundServo
from echoguide.slots import LatestSlot

logger = logging.getLogger(__name__)

__all__ = ["PipelineTiming", "ServoRig", "servo_tank_rig", "servo_heart_rig", "ServoRun", "ServoMetrics", "simulate_servo",
           "servo_metrics", "lag_by_xcorr_s", "RealtimeServo", "RealtimeTracking"]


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


@dataclass
class ServoRig:
    """A simulated servo set-up: the scene, the true registration, the robot's kinematics.

    Parameters
    ----------
    scene : Scene
        Its instrument pose must be ``rig.instrument_placement`` (a callable
        reading the pose the rig was last told, see :meth:`hold`).
    robot_from_us : (4, 4) array or callable t_s -> (4, 4)
        The true registration (a callable for a moving probe).
    kinematics : PortKinematics
    tip_offset_us_mm : (3,) desired tip position relative to the target, us frame.
    wrist0_mm : (3,) initial wrist position (robot frame).
    target_center_us : callable t_s -> (3,) true target position in the us frame.
    motion_axis_us : (3,) the target's direction of travel (us frame), for the 1-D plots and the lag.
    r_peaks_s : (n,) times of the EKG R-peaks (for predictors that use them), or None.
    """

    scene: object
    robot_from_us: np.ndarray | Callable
    kinematics: PortKinematics
    tip_offset_us_mm: np.ndarray
    wrist0_mm: np.ndarray
    target_center_us: Callable
    motion_axis_us: np.ndarray
    r_peaks_s: np.ndarray | None = None
    _placement: object = field(default=None, repr=False)

    def robot_from_us_at(self, t_s: float) -> np.ndarray:
        T = self.robot_from_us
        return T(t_s) if callable(T) else T

    def placement_for_wrist(self, wrist_mm, t_s: float):
        """The instrument's true pose in the us frame for a true wrist position at ``t_s``."""
        from echoguide.sim import InstrumentPlacement

        us_from_instr = geometry.invert_transform(self.robot_from_us_at(t_s)) @ self.kinematics.robot_from_instr(wrist_mm)
        return InstrumentPlacement(us_from_instr[:3, 3], us_from_instr[:3, 2], float(geometry.roll_from_frame(us_from_instr)))

    def hold(self, placement) -> None:
        """Set the pose that :meth:`instrument_placement` returns (the next render uses it)."""
        self._placement = placement

    def instrument_placement(self, t_s: float):
        return self._placement

    def desired_tip_robot(self, t_s: float) -> np.ndarray:
        """True desired tip (robot frame): the true target plus the offset, through the true registration."""
        p_us = np.asarray(self.target_center_us(t_s), dtype=float) + self.tip_offset_us_mm
        return geometry.apply_transform(self.robot_from_us_at(t_s), p_us)


def servo_tank_rig(*, bpm: float = 60.0, rhythm=None, seed: int = 0, cam_stroke_mm: float | None = None,
                   shaft_length_mm: float = 150.0,
                   port_distance_mm: float = 75.0, tip_offset_us_mm=(0.0, 0.0, -6.0),
                   shaft_elevation_deg: float = 25.0, roll_rad: float = math.pi,
                   robot_from_us: np.ndarray | Callable | None = None, probe_drift_mm_s: float = 0.0,
                   probe=None) -> ServoRig:
    """The thesis' chapter 4 tank (Fig. 4.5): X target on a cam, robot-held anchor driver through a port.

    The target moves along the probe's x axis ("left to right") following PC1
    of the mitral motion (:class:`~echoguide.sim.CamProfile`). The tip rests
    ``tip_offset_us_mm`` from the target's mean position; the shaft leaves
    toward -x, ``shaft_elevation_deg`` above the plane of the transducer face
    (the thesis' phi of Fig. 3.5), with the helical marker's mid-turn facing
    the probe (``roll_rad`` = pi: near roll 0 the helix's two ends both face
    it and the roll read-out is ambiguous), and the port is
    ``port_distance_mm`` up the shaft from the resting tip, the wrist
    ``shaft_length_mm`` up. The robot base frame is rotated 30 degrees from
    the us frame about (1, 1, 0) and offset, so that registration errors in
    rotation matter, with its origin near the resting wrist. ``cam_stroke_mm``:
    the follower's peak-to-peak travel (default the full human PC1, 14.4 mm).
    ``probe_drift_mm_s``: the probe, and the scene it images, slide relative
    to the robot at this speed along us (0.6, 0, 0.8) (with the default
    registration only; 0: clamped, as in the thesis).
    """
    from echoguide.sim import THESIS_PROBE, ServoTankScene

    probe = THESIS_PROBE if probe is None else probe
    centre = np.array([0.0, 0.0, 0.6 * probe.extent_mm[2]])
    el = math.radians(shaft_elevation_deg)
    d_us = np.array([-math.cos(el), 0.0, -math.sin(el)])  # tip -> handle, toward -x and the probe
    rig = _port_rig(centre, tip_offset_us_mm, d_us, roll_rad=roll_rad, shaft_length_mm=shaft_length_mm,
                    port_distance_mm=port_distance_mm, robot_from_us=robot_from_us, probe_drift_mm_s=probe_drift_mm_s)
    scene = ServoTankScene(rig.instrument_placement, bpm=bpm, rhythm=rhythm, cam_stroke_mm=cam_stroke_mm,
                           target_center_mm=centre, seed=seed, probe=probe)
    rig.scene = scene
    rig.target_center_us = lambda t: scene.target_at(t).center_mm
    rig.motion_axis_us = scene.cam_axis.copy()
    if rhythm is not None:
        rig.r_peaks_s = np.asarray(rhythm.r_peaks_s, dtype=float)
    else:
        period = 60.0 / float(bpm)
        rig.r_peaks_s = np.arange(0.0, 3600.0, period)  # cam phase 0 at t = 0
    rig.hold(rig.placement_for_wrist(rig.wrist0_mm, 0.0))
    return rig


def servo_heart_rig(*, bpm: float = 60.0, variability: float = 0.0, premature_beat_rate: float = 0.0,
                    seed: int = 0, duration_s: float = 3600.0, tip_offset_us_mm=(0.0, 0.0, 5.0),
                    approach_deg: float = 70.0, roll_rad: float = math.pi, shaft_length_mm: float = 150.0,
                    port_distance_mm: float = 40.0, probe=None) -> ServoRig:
    """The servo inside the simulated beating heart (:class:`~echoguide.sim.BeatingHeartScene`).

    The probe is on the apex; the X fiducial rides on the annuloplasty ring
    at the mitral annulus, which moves with the human mitral motion (PC1
    along the beam, 14.4 mm peak to peak) at the rhythm's rate. The anchor
    driver enters through a port in the left-atrial wall (thesis section
    3.3.3): the shaft leaves the tip toward +x and away from the probe,
    ``approach_deg`` from the beam axis, so its acoustic shadow falls
    beyond the valve, not on the fiducial. The tip is held
    ``tip_offset_us_mm`` from the target (default 5 mm on its atrial side).
    The rhythm (``bpm``, ``variability``, ``premature_beat_rate``, ``seed``)
    drives both the valve and the simulated EKG's R-peaks; it is generated
    for ``duration_s``.
    """
    from echoguide.sim import THESIS_PROBE, BeatingHeartScene

    probe = THESIS_PROBE if probe is None else probe
    holder: dict = {}
    scene = BeatingHeartScene(bpm=bpm, variability=variability, premature_beat_rate=premature_beat_rate,
                              duration_s=duration_s, instrument_pose=lambda t: holder["rig"].instrument_placement(t),
                              seed=seed, probe=probe)
    beat = np.linspace(0.0, 60.0 / bpm, 50, endpoint=False) + float(scene.rhythm.r_peaks_s[0])
    centre = np.mean([scene.target_at(float(t)).center_mm for t in beat], axis=0)
    a = math.radians(approach_deg)
    d_us = np.array([math.sin(a), 0.0, math.cos(a)])  # tip -> handle: through the atrium
    rig = _port_rig(centre, tip_offset_us_mm, d_us, roll_rad=roll_rad, shaft_length_mm=shaft_length_mm,
                    port_distance_mm=port_distance_mm)
    holder["rig"] = rig
    rig.scene = scene
    rig.target_center_us = lambda t: scene.target_at(t).center_mm
    rig.motion_axis_us = np.asarray(scene.scene_from_pc[:, 0], dtype=float).copy()
    rig.r_peaks_s = np.asarray(scene.rhythm.r_peaks_s, dtype=float)
    rig.hold(rig.placement_for_wrist(rig.wrist0_mm, 0.0))
    return rig


def _port_rig(centre_us, tip_offset_us_mm, d_us, *, roll_rad: float, shaft_length_mm: float,
              port_distance_mm: float, robot_from_us=None, probe_drift_mm_s: float = 0.0) -> ServoRig:
    """The robot side of a rig: port, wrist and registration for a tip resting at ``centre + offset``.

    ``d_us``: unit shaft direction from the tip toward the handle (us frame).
    The default robot base frame is rotated 30 degrees from the us frame
    about (1, 1, 0) and offset, so that registration errors in rotation
    matter, with its origin near the resting wrist.
    """
    offset = np.asarray(tip_offset_us_mm, dtype=float)
    tip0_us = np.asarray(centre_us, dtype=float) + offset
    port_us = tip0_us + port_distance_mm * d_us
    wrist_us = tip0_us + shaft_length_mm * d_us
    if robot_from_us is None:
        R = geometry.axis_angle_to_rotation(np.array([1.0, 1.0, 0.0]) / math.sqrt(2), math.radians(30.0))
        robot_from_us = geometry.make_transform(R, -R @ wrist_us + np.array([10.0, -5.0, 20.0]))
        if probe_drift_mm_s:
            base, v = robot_from_us, float(probe_drift_mm_s) * np.array([0.6, 0.0, 0.8])
            robot_from_us = lambda t_s: base @ geometry.make_transform(None, v * t_s)  # noqa: E731
    elif probe_drift_mm_s:
        raise ValueError("probe_drift_mm_s applies to the default registration; pass a callable robot_from_us instead")
    T0 = robot_from_us(0.0) if callable(robot_from_us) else robot_from_us
    port_robot = geometry.apply_transform(T0, port_us)
    # gimbal roll in the robot frame that gives the instrument a roll of roll_rad in the us frame at rest
    us_instr = geometry.frame_from_axis(tip0_us, d_us, roll_rad)
    roll_robot = float(geometry.roll_from_frame(T0 @ us_instr))
    kin = PortKinematics(port_robot, shaft_length_mm, roll_robot)
    return ServoRig(scene=None, robot_from_us=robot_from_us, kinematics=kin, tip_offset_us_mm=offset,
                    wrist0_mm=geometry.apply_transform(T0, wrist_us), target_center_us=lambda t: None,
                    motion_axis_us=np.zeros(3))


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


# --------------------------------------------------------------------------- real time


class _ThreadedLoop:
    """Named worker threads that stop together: the first one to fail stops the rest (``failed``)."""

    def _init_threads(self, tracker_process: bool = False, tracking_priority: int = 0) -> None:
        self.tracker_process = bool(tracker_process)
        self.tracking_priority = tracking_priority  # validated by the caller (RealtimeServo)
        self.tracking_real_time = False  # whether the tracker processes and their feeding thread got SCHED_FIFO
        self._process = None  # the TrackerProcess, while started
        self._compute_ms = {"instrument": collections.deque(maxlen=10_000), "target": collections.deque(maxlen=10_000)}
        self._compute_lock = threading.Lock()  # a deque cannot be copied while another thread appends
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._errors: list[BaseException] = []

    def _start_threads(self, workers) -> None:
        # Every object alive now (numba, numpy, the scene: hundreds of thousands) moves to the
        # collector's permanent generation: a full collection otherwise scans them all, holding the
        # GIL for ~85 ms, and the stalled 1 kHz loop lets the robot run open loop (9-24 mm tip
        # excursions measured on 2 cores). The collector still runs, on what the loop allocates.
        gc.collect()
        gc.freeze()
        for name, fn in workers:
            th = threading.Thread(target=self._guard(fn), name=f"echoguide-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def _join_threads(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for th in self._threads:
            th.join(max(0.0, deadline - time.monotonic()))
        self._threads = []
        gc.unfreeze()

    def _tracking_workers(self, parallel: bool, instrument_step, target_step) -> tuple[dict, tuple]:
        """The mailboxes (name -> LatestSlot) and thread bodies running both trackers on the newest volume.

        With ``self.tracker_process`` the trackers run in a
        :class:`~echoguide.tracker_process.TrackerProcess` (:meth:`_process_step`): one
        thread hands it each newest volume and waits, without the GIL, for its answers.

        ``parallel``: one thread per tracker, each with its own mailbox.
        Otherwise one thread runs the instrument tracker, then the target
        tracker on the same volume (its ``exclude`` is that volume's
        instrument pose). On two cores the sequential order is faster for
        both: parallel trackers fight each other (and the simulator) for the
        cores and for the GIL their Python parts need, and each took ~2x as long.
        ``instrument_step(item)`` returns the instrument pose;
        ``target_step(item, instrument_pose)``.
        """
        def drain(slot, step):
            def run():
                if self._process is not None and self.tracking_priority > 0:
                    self.tracking_real_time = self._process.real_time and scheduling.real_time(
                        self.tracking_priority)
                while not self._stop.is_set():
                    item = slot.get(0.2)
                    if item is not None:
                        step(item)
            return run

        if self.tracker_process:
            slots = {"trackers": LatestSlot()}
            return slots, (("track", drain(slots["trackers"], self._process_step)),)
        if parallel:
            slots = {"instrument": LatestSlot(), "target": LatestSlot()}
            return slots, (("track-instrument", drain(slots["instrument"], instrument_step)),
                           ("track-target", drain(slots["target"], lambda item: target_step(item, None))))
        slots = {"trackers": LatestSlot()}
        return slots, (("track", drain(slots["trackers"], lambda item: target_step(item, instrument_step(item)))),)

    def _start_tracker_process(self, warm_up) -> None:
        """With ``tracker_process``: start the tracker process(es), which track ``warm_up`` once first."""
        if self.tracker_process:
            from echoguide.tracker_process import TrackerProcess

            self._process = TrackerProcess(self.instrument_tracker, self.target_tracker,
                                           parallel=self.parallel_trackers, warm_up=warm_up,
                                           priority=self.tracking_priority).start()

    def _close_tracker_process(self) -> None:
        if self._process is not None:
            self._process.close()
            self._process = None

    def _process_step(self, item) -> None:
        """Track one volume in the tracker process(es); use each pose as it arrives."""
        for kind, pose in self._process.track(item[0], exclude=self._instrument):
            if kind == "instrument":
                self._use_instrument(item, pose)
            else:
                self._use_target(item, pose)
            with self._compute_lock:
                self._compute_ms[kind].append(1e3 * self._process.last_compute_s[kind][0])

    def _compute_percentiles(self) -> dict | None:
        """Per tracker, median and p99 (ms) of its compute time in the tracker process (None with threads)."""
        if not self.tracker_process:
            return None
        with self._compute_lock:
            held = {k: list(v) for k, v in self._compute_ms.items()}
        return {k: _percentiles(v) for k, v in held.items()}

    @property
    def failed(self) -> BaseException | None:
        """The exception that ended a worker thread, if one did."""
        return self._errors[0] if self._errors else None

    def _guard(self, fn):
        def run():
            try:
                fn()
            except BaseException as exc:  # a dead worker must stop the loop (and the robot), not vanish
                logger.exception("pipeline thread failed")
                self._errors.append(exc)
                self._stop.set()
        return run

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _default_parallel(parallel_trackers: bool | None, tracker_process: bool, cpus: int) -> bool:
    """One worker per tracker? Processes: yes (no shared GIL); threads: only with 4 or more CPUs."""
    if parallel_trackers is not None:
        return bool(parallel_trackers)
    return bool(tracker_process) or cpus >= 4


def _percentiles(values_ms) -> dict:
    v = np.asarray(values_ms, dtype=float)
    if not v.size:
        return {"median": None, "p99": None}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _found_fractions(results) -> dict:
    """Per tracker, the fraction of its results that found the object (None before any)."""
    out = {}
    for name in ("instrument", "target"):
        found = [r[4] for r in results if r[0] == name]
        out[name] = float(np.mean(found)) if found else None
    return out


_SWITCH_INTERVAL_S = 0.0005  # GIL switch interval while a real-time loop runs (see RealtimeServo)


class RealtimeServo(_ThreadedLoop):
    """The same loop in real time: an acquisition thread, tracking thread(s), a 1 kHz control thread.

    Threads rather than asyncio: the work is numba kernels that release the
    GIL (``nogil=True``) and a control loop that must tick at 1 kHz; threads
    let the trackers run truly in parallel with the loop. Hand-offs are
    :class:`LatestSlot` mailboxes (no queue anywhere); the servo state is
    guarded by one lock, held only for the short servo calls.

    ``tracker_process``: the trackers run in child processes
    (:class:`~echoguide.tracker_process.TrackerProcess`, started by
    :meth:`start`), so their Python work does not share this process' GIL
    with the control loop; the trackers must be picklable and the main
    module import-safe (``if __name__ == "__main__"``), as for any spawned
    process. ``parallel_trackers``: one worker per tracker on each newest
    volume (the target then excludes the newest instrument pose known, from
    an earlier volume), or (False) one worker running the instrument tracker
    and then the target tracker with that volume's pose excluded. Default:
    parallel with processes, and with threads only on 4 or more usable CPUs
    (parallel threads fight over the GIL: see
    :meth:`_ThreadedLoop._tracking_workers`). Measured on 2 cores, demo,
    receive to pose median / p99: threads one after the other 12-14 / 22-28 ms,
    one process 9.5-12 / 18-35 ms, a process per tracker 8.6-10.5 / 17.5-23.5 ms
    (simulator in the acquisition thread); with the simulator in its own
    process and pinned tracker processes 9.5-14.4 / 16.5-34 ms, the spread
    set by how busy the VM's host was.
    ``simulator_threads``: numba
    threads of the simulator (default: with ``rig_factory``, all usable
    CPUs; in the acquisition thread, all but one, at least 1). ``simulator_nice``: on Linux the
    simulator (and the numba threads it starts) runs at this
    lower priority (nice value, default 10): the simulator stands in for
    the scanner, a separate machine in real use, and must not delay the
    trackers or the control loop when they need a core. (In the
    acquisition thread a parallel simulator at low priority was worse: each
    parallel region waits for its slowest, preempted thread; on 2 cores it
    fell to 15 volumes/s. In its own process, with the trackers and their
    feeding thread real-time, two threads on 2 cores delivered 486-495
    volumes in 20 s against 358-402 with one, and receive-to-pose p99 fell
    from 16.5-32.5 ms to 12.7-17.7 ms.)
    ``tracking_priority``: with ``tracker_process`` on Linux, the tracker
    processes' main threads, the thread feeding them and (with
    ``rig_factory``) the acquisition thread, which then only waits and hands
    volumes on, ask for ``SCHED_FIFO`` at this priority (0: never; it must
    be below ``control_priority``, so the control loop still preempts them;
    ``metrics()`` reports ``tracking_real_time``). A volume's path from
    arrival to pose then never queues behind the simulator or any normal
    thread. Measured in the demo on a 2-core VM (20 s runs, two simulator
    threads): receive-to-pose p99 12.7 / 14.9 / 15.4 / 17.7 ms against
    21.7 / 23.5 ms without.
    ``control_priority``: on Linux the control thread asks for the
    real-time ``SCHED_FIFO`` policy at this priority (1-99; 0: never) and
    keeps the normal one where that is not permitted (``metrics()`` reports
    ``control_real_time``). Measured in the demo on a 2-core VM (20 s runs):
    late steps fell from 1,700-2,100 to 350-700 and the 30-37 ms gaps went
    away; the receive-to-pose latency did not change measurably. Rare
    stalls of 50-190 ms (one run in five or so, the robot's command
    watchdog then brakes it) happened with either policy: a normal thread
    was once seen runnable but not running for 60 ms, and a real-time one
    still stalled, so their cause is not the scheduler alone. In the two
    real-time stalls caught by a monitor outside the process the control
    thread was running throughout: its CPU time grew with the wall clock,
    it made no context switch, and the VM reported no steal time; one sat
    33 ms inside :meth:`SimulatedPhantom.read` (a few numpy operations). The
    time is lost outside echoguide's code, in the kernel or the VM's host
    (which, the monitor cannot tell). While the loop runs, the process' GIL switch interval is 0.5 ms
    (restored by :meth:`stop`): a thread that waits for the GIL otherwise
    waits up to 5 ms.
    ``rig_factory``: the simulator renders in a child process
    (:class:`~echoguide.scanner_process.ScannerProcess`, started by
    :meth:`start`) that builds its own rig with ``rig_factory()`` (picklable,
    e.g. ``functools.partial(servo_heart_rig, seed=0)``; it must build the
    same rig as ``rig``, which :meth:`start` checks). In this process a
    low-priority simulator holds the GIL during its Python parts (see the
    scanner module for what moving it out measurably changed).

    The acquisition thread renders the rig's scene at ``rate_hz`` on the wall
    clock with the instrument where the robot is, waits out the modelled
    imaging delay, and posts the volume. Tracking durations are whatever the
    trackers take. The control thread advances the simulated robot by the
    measured wall-clock step. ``on_volume(volume, truth)`` and
    ``on_state(dict)`` callbacks (e.g. the web viewer's hub) are called from
    the acquisition and tracking threads; keep them fast.
    """

    def __init__(self, rig: ServoRig, *, servo: UltrasoundServo, instrument_tracker, target_tracker,
                 robot: Robot | None = None, timing: PipelineTiming = PipelineTiming(),
                 on_volume: Callable | None = None, on_state: Callable | None = None,
                 history_s: float = 2.0, trace_s: float = 3600.0, parallel_trackers: bool | None = None,
                 simulator_threads: int | None = None, simulator_nice: int = 10,
                 tracker_process: bool = False, rig_factory: Callable | None = None,
                 control_priority: int = 10, tracking_priority: int = 5) -> None:
        cpus = _usable_cpus()
        if simulator_threads is not None and (not isinstance(simulator_threads, int) or simulator_threads < 1):
            raise ValueError(f"simulator_threads must be a positive int or None, got {simulator_threads!r}")
        self.parallel_trackers = _default_parallel(parallel_trackers, tracker_process, cpus)
        if not isinstance(simulator_nice, int) or not 0 <= simulator_nice <= 19:
            raise ValueError(f"simulator_nice must be an int in [0, 19], got {simulator_nice!r}")
        if simulator_threads is None:
            simulator_threads = cpus if rig_factory is not None else max(1, cpus - 1)
        self.simulator_threads = simulator_threads
        self.simulator_nice = simulator_nice
        if rig_factory is not None and not callable(rig_factory):
            raise TypeError("rig_factory must be callable or None")
        self.rig_factory = rig_factory
        if not isinstance(control_priority, int) or not 0 <= control_priority <= 99:
            raise ValueError(f"control_priority must be an int in [0, 99], got {control_priority!r}")
        self.control_priority = control_priority
        self.control_real_time = False  # whether the control thread got SCHED_FIFO
        self._switch_interval_s = None  # the process' GIL switch interval before start()
        self._scanner = None  # the ScannerProcess, while started
        self.rig = rig
        self.servo = servo
        self.instrument_tracker = instrument_tracker
        self.target_tracker = target_tracker
        # the simulated robot's command watchdog brakes it once the control loop has been silent for
        # 25 periods (a stalled host); the loop's own gaps reach 15-35 ms a few times a minute on 2 cores
        self.robot = robot if robot is not None else SimulatedPhantom(
            wrist_mm=rig.wrist0_mm, command_timeout_s=25.0 / timing.control_hz)
        self.timing = timing
        self.on_volume = on_volume
        self.on_state = on_state
        self._lock = threading.Lock()  # servo + robot
        if not isinstance(tracking_priority, int) or not 0 <= tracking_priority < max(control_priority, 1):
            raise ValueError("tracking_priority must be an int in [0, control_priority) "
                             f"(got {tracking_priority!r}, control_priority {control_priority})")
        self._init_threads(tracker_process, tracking_priority)
        self._volumes, self._trackers = self._tracking_workers(self.parallel_trackers, self._instrument_step,
                                                               self._target_step)
        self._instrument = None
        self._target = None
        self._t0 = 0.0
        n_hist = int(history_s * timing.control_hz)
        self._hist_t = np.full(n_hist, -np.inf)
        self._hist_w = np.zeros((n_hist, 3))
        self._hist_i = 0
        self._metrics_lock = threading.Lock()
        # per pose result: (tracker, acquired_s, received_s, published_s, found); bounded
        self._results: collections.deque = collections.deque(maxlen=int(trace_s * timing.rate_hz * 2))
        # every 10th control step: (t_s, |tip - desired| mm, tip and desired along the motion axis mm)
        self._trace: collections.deque = collections.deque(maxlen=int(trace_s * timing.control_hz / 10))
        self.frames = 0
        self.control_overruns = 0
        self.control_step_max_s = 0.0
        self.t0_unix_s = math.nan

    # -- clock
    def now(self) -> float:
        return time.monotonic() - self._t0

    def start(self) -> "RealtimeServo":
        """Start the threads (and first the scanner and tracker processes, which take a few seconds)."""
        try:
            warm_up = None
            if self.rig_factory is not None:
                from echoguide.scanner_process import ScannerProcess, rig_fingerprint

                self._scanner = ScannerProcess(self.rig_factory, nice=self.simulator_nice,
                                               threads=self.simulator_threads).start()
                if self._scanner.fingerprint != rig_fingerprint(self.rig):
                    raise ValueError("rig_factory() builds another rig than the loop's "
                                     f"({self._scanner.fingerprint} != {rig_fingerprint(self.rig)})")
                if self.tracker_process:
                    warm_up = self._scanner.render(0.0, 0, self.rig.wrist0_mm).volume
            elif self.tracker_process:
                warm_up = self.rig.scene.simulate(0.0, 0).volume
            self._start_tracker_process(warm_up)
        except BaseException:
            self._close_scanner()
            raise
        self._t0 = time.monotonic()
        self.t0_unix_s = time.time()
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        self._start_threads((("acquire", self._acquire), *self._trackers, ("control", self._control)))
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        for slot in self._volumes.values():
            slot.close()
        self._join_threads(timeout_s)
        if self._switch_interval_s is not None:
            sys.setswitchinterval(self._switch_interval_s)
            self._switch_interval_s = None
        self._close_tracker_process()
        self._close_scanner()

    def _close_scanner(self) -> None:
        if self._scanner is not None:
            self._scanner.close()
            self._scanner = None

    def _wrist_at(self, t_s: float) -> np.ndarray:
        with self._lock:
            i = int(np.argmin(np.abs(self._hist_t - t_s)))
            return self._hist_w[i].copy()

    def _acquire(self) -> None:
        import numba  # the simulator's kernels are numba's; its thread count is per calling thread

        if self._scanner is None:  # this thread renders
            numba.set_num_threads(min(self.simulator_threads, numba.config.NUMBA_NUM_THREADS))
            scheduling.lower_priority(self.simulator_nice)
        elif self.tracker_process and self.tracking_priority > 0:  # this thread only waits and hands on
            scheduling.real_time(self.tracking_priority)
        period = 1.0 / self.timing.rate_hz
        n = 0
        while not self._stop.is_set():
            t_acq = n * period
            wait = t_acq - self.now()
            if wait > 0 and self._stop.wait(wait):
                break
            if self.now() - t_acq > period:  # fell behind: skip to the present
                n = int(self.now() / period) + 1
                continue
            with self._lock:
                w = self.robot.true_wrist_mm if hasattr(self.robot, "true_wrist_mm") else self.robot.read().wrist_mm
            if self._scanner is not None:
                sim = self._scanner.render(t_acq, n, w)
            else:
                self.rig.hold(self.rig.placement_for_wrist(w, t_acq))
                sim = self.rig.scene.simulate(t_acq, n)
            ready = t_acq + self.timing.imaging_delay_s
            wait = ready - self.now()
            if wait > 0 and self._stop.wait(wait):
                break
            item = (sim.volume, sim.truth, t_acq, self.now())
            for slot in self._volumes.values():
                slot.put(item)
            self.frames += 1
            if self.on_volume is not None:
                self.on_volume(sim.volume, sim.truth, self.t0_unix_s + t_acq)
            n += 1

    def _instrument_step(self, item):
        return self._use_instrument(item, self.instrument_tracker.update(item[0]))

    def _use_instrument(self, item, pose):
        volume, truth, t_acq, t_recv = item
        self._instrument = pose
        w = self._wrist_at(t_acq)
        with self._lock:
            self.servo.add_instrument(pose, w)
        with self._metrics_lock:
            self._results.append(("instrument", t_acq, t_recv, self.now(), pose.found))
        self._publish_state(t_acq, truth)
        return pose

    def _target_step(self, item, instrument_pose) -> None:
        exclude = instrument_pose if instrument_pose is not None else self._instrument
        self._use_target(item, self.target_tracker.update(item[0], exclude=exclude))

    def _use_target(self, item, pose) -> None:
        volume, truth, t_acq, t_recv = item
        self._target = pose
        t_done = self.now()
        with self._lock:
            self.servo.add_target(pose, received_s=t_recv, tracked_s=t_done)
        with self._metrics_lock:
            self._results.append(("target", t_acq, t_recv, t_done, pose.found))
        self._publish_state(t_acq, truth)

    def _publish_state(self, t_acq, truth) -> None:
        """Report the newest poses of both trackers in the us frame (the schema of :mod:`echoguide.web.hub`).

        Each state carries both, so a viewer that keeps one state per frame
        never loses one overlay when the other tracker publishes.
        """
        if self.on_state is None:
            return
        with self._lock:
            wrist = self.robot.true_wrist_mm if hasattr(self.robot, "true_wrist_mm") else self.robot.read().wrist_mm
            est = self.servo.registration_estimate
            registered = self.servo.registered
        inst, target = self._instrument, self._target
        state = {"t_s": float(t_acq), "acquired_unix_s": self.t0_unix_s + float(t_acq),
                 "frame_index": None if truth is None else int(truth.frame_index),
                 "source": "pipeline", "registered": registered}
        if inst is not None:
            state["instrument"] = {"tip_mm": None if not inst.found else inst.tip_mm.tolist(),
                                   "direction": None if not inst.found else inst.direction.tolist(),
                                   "status": inst.status}
        if target is not None:
            state["target"] = {"position_mm": target.position_mm.tolist() if target.found else None,
                               "normal": target.normal.tolist() if target.found else None,
                               "status": target.status}
        if est is not None:
            us_from_robot = geometry.invert_transform(est.robot_from_us)
            tip_us = geometry.apply_transform(us_from_robot, self.rig.kinematics.tip_for_wrist(wrist))
            with self._metrics_lock:
                err = self._trace[-1][1] if self._trace else None
            state["robot"] = {"port_mm": geometry.apply_transform(us_from_robot, self.rig.kinematics.port_mm).tolist(),
                              "tip_mm": tip_us.tolist(), "error_mm": err,
                              "status": "registered" if registered else "registering"}
        self.on_state(state)

    def _control(self) -> None:
        if self.control_priority > 0:
            self.control_real_time = scheduling.real_time(self.control_priority)
        dt = 1.0 / self.timing.control_hz
        next_t = self.now()
        last = next_t
        k = 0
        peaks = self.rig.r_peaks_s if self.rig.r_peaks_s is not None else np.empty(0)
        i_peak = int(np.searchsorted(peaks, next_t))
        while not self._stop.is_set():
            next_t += dt
            wait = next_t - self.now()
            if wait > 0:
                time.sleep(wait)
            else:
                self.control_overruns += 1
                if self.control_real_time:  # a real-time thread that never sleeps would starve its CPU
                    time.sleep(1e-5)
                if wait < -0.05:  # far behind (process stalled): resynchronise
                    next_t = self.now()
            t = self.now()
            step = max(1e-5, t - last)
            last = t
            if step > self.control_step_max_s:
                self.control_step_max_s = step
            with self._lock:
                while i_peak < peaks.size and peaks[i_peak] <= t:  # the simulated EKG
                    self.servo.observe_r_peak(float(peaks[i_peak]))
                    i_peak += 1
                if isinstance(self.robot, SimulatedPhantom):
                    self.robot.advance(step)
                state = self.robot.read()
                out = self.servo.command(t, state)
                self.robot.command_force(out.force_N)
                i = self._hist_i % self._hist_t.size
                self._hist_t[i] = t
                self._hist_w[i] = state.wrist_mm
                self._hist_i += 1
            k += 1
            if k % 10 == 0:
                tip = self.rig.kinematics.tip_for_wrist(state.wrist_mm)
                want = self.rig.desired_tip_robot(t)
                axis = self.rig.robot_from_us_at(t)[:3, :3] @ self.rig.motion_axis_us
                with self._metrics_lock:  # deques cannot be copied while another thread appends
                    self._trace.append((t, float(np.linalg.norm(tip - want)), float(tip @ axis), float(want @ axis)))
        with self._lock:  # stopping: no force left on the robot
            self.robot.command_force(np.zeros(3))

    def metrics(self, *, window_s: float = 5.0, settle_s: float = 0.0) -> dict:
        """Snapshot of the run so far.

        ``latency_ms_median`` / ``latency_ms_p99``: from a volume's acquisition
        to a pose computed from it being available to the control loop, over
        every pose result of both trackers (the acquisition-to-receive part is
        the modelled imaging delay, ``timing.imaging_delay_s``, or the
        simulator's render time where that is longer: a volume is stamped
        with the instant it depicts);
        ``receive_to_pose_ms``: the same from the volume's arrival in
        echoguide (the software's own share); ``latency_by_tracker_ms``: per
        tracker. ``tip_error_rms_mm``: over the last ``window_s``;
        ``tip_error_rms_mm_all`` / ``tip_error_max_mm_all``: over the run
        from ``settle_s`` on (registration and the first approach excluded).
        ``control_step_max_ms``: the longest interval between two control
        steps (a stalled loop); ``control_real_time``: whether the control
        thread runs under ``SCHED_FIFO`` (see ``control_priority``); ``tracking_real_time``: whether
        the tracker processes and the thread feeding them do (``tracking_priority``); ``robot_watchdog_trips``: how often the
        simulated robot's command watchdog braked it (None for another robot).
        ``tracker_compute_ms``: with ``tracker_process``, each tracker's own
        time per volume in its process (median, p99), else None.
        """
        with self._metrics_lock:
            results = list(self._results)
            trace = np.asarray(list(self._trace), dtype=float).reshape(-1, 4)

        acq = [1e3 * (r[3] - r[1]) for r in results if r[4]]
        recv = [1e3 * (r[3] - r[2]) for r in results if r[4]]
        by = {name: _percentiles([1e3 * (r[3] - r[1]) for r in results if r[0] == name and r[4]])
              for name in ("instrument", "target")}
        recent = trace[trace[:, 0] >= trace[-1, 0] - window_s, 1] if trace.size else trace[:, 1]
        settled = trace[trace[:, 0] >= settle_s, 1]
        a = _percentiles(acq)
        return {"frames": self.frames,
                "dropped_volumes": {k: v.overwritten for k, v in self._volumes.items()},
                "latency_ms_median": a["median"], "latency_ms_p99": a["p99"],
                "receive_to_pose_ms": _percentiles(recv), "latency_by_tracker_ms": by,
                "imaging_delay_ms": 1e3 * self.timing.imaging_delay_s,
                "found_fraction": _found_fractions(results),
                "tip_error_rms_mm": float(np.sqrt(np.mean(recent ** 2))) if recent.size else None,
                "tip_error_rms_mm_all": float(np.sqrt(np.mean(settled ** 2))) if settled.size else None,
                "tip_error_max_mm_all": float(settled.max()) if settled.size else None,
                "registered": bool(self.servo.registered),
                "control_overruns": self.control_overruns,
                "control_step_max_ms": 1e3 * self.control_step_max_s,
                "control_real_time": self.control_real_time,
                "tracking_real_time": self.tracking_real_time,
                "robot_watchdog_trips": getattr(self.robot, "watchdog_trips", None),
                "tracker_compute_ms": self._compute_percentiles()}

    def traces(self) -> dict:
        """The run's logs as arrays, for plots and reports.

        ``t_s``, ``error_mm``, ``tip_axis_mm``, ``target_axis_mm``: every 10th
        control step (tip and desired tip along the target's axis of motion,
        robot frame); ``results``: one row per pose result, columns
        (acquired_s, received_s, published_s, found) and ``result_tracker``
        (its tracker's name).
        """
        with self._metrics_lock:
            trace = np.asarray(list(self._trace), dtype=float).reshape(-1, 4)
            results = list(self._results)
        return {"t_s": trace[:, 0], "error_mm": trace[:, 1], "tip_axis_mm": trace[:, 2],
                "target_axis_mm": trace[:, 3],
                "results": np.asarray([r[1:] for r in results], dtype=float).reshape(-1, 4),
                "result_tracker": np.asarray([r[0] for r in results], dtype=object)}


class RealtimeTracking(_ThreadedLoop):
    """Both trackers, in real time, on volumes from an outside source (no robot in the loop).

    For ``echoguide demo --source igtl://HOST:PORT``: volumes come from an
    OpenIGTLink sender (a scanner, PLUS, a recording replayed by pyigtl);
    the robot of :class:`RealtimeServo` is not in those images, so the loop
    is open: the instrument and target trackers run in their own threads on
    the newest volume (older ones are skipped and counted) and their poses
    go to ``on_state`` in the viewer's schema.

    Parameters
    ----------
    source : IgtlVolumeSource-like
        Has ``received_volumes()`` yielding items with ``volume`` and
        ``received_s`` (``time.perf_counter()`` at arrival), and ``close()``.
    instrument_tracker, target_tracker : the trackers (``update(volume)``;
        the target's with ``exclude=`` the newest instrument pose).
    on_volume, on_state : callbacks as for :class:`RealtimeServo`.

    Latencies are measured from a volume's arrival: the sender's clock is
    not ours, so the scanner's own delay is not included.
    ``parallel_trackers`` and ``tracker_process`` as for :class:`RealtimeServo`;
    ``warm_up``: a volume the tracker process tracks once before :meth:`start`
    returns (its kernels load then, not on the first streamed volume).
    """

    def __init__(self, source, *, instrument_tracker, target_tracker, on_volume: Callable | None = None,
                 on_state: Callable | None = None, max_results: int = 200_000,
                 parallel_trackers: bool | None = None, tracker_process: bool = False,
                 warm_up=None) -> None:
        self.parallel_trackers = _default_parallel(parallel_trackers, tracker_process, _usable_cpus())
        self.source = source
        self.instrument_tracker = instrument_tracker
        self.target_tracker = target_tracker
        self.on_volume = on_volume
        self.on_state = on_state
        self._init_threads(tracker_process)
        self._warm_up = warm_up
        self._volumes, self._trackers = self._tracking_workers(self.parallel_trackers, self._instrument_step,
                                                               self._target_step)
        self._instrument = None
        self._target = None
        self._lock = threading.Lock()
        self._results: collections.deque = collections.deque(maxlen=max_results)
        self.frames = 0
        self.frames_untrackable = 0  # received volumes the trackers cannot search (2-D, tiny, bad grey scale)
        self._perf0 = time.perf_counter()
        self._unix0 = time.time()

    def start(self) -> "RealtimeTracking":
        """Start the threads (first the tracker process, with ``tracker_process``; ``warm_up``: a volume
        it tracks once before the clock starts)."""
        self._start_tracker_process(self._warm_up)
        self._perf0, self._unix0 = time.perf_counter(), time.time()
        self._start_threads((("receive", self._receive), *self._trackers))
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self.source.close()
        for slot in self._volumes.values():
            slot.close()
        self._join_threads(timeout_s)
        self._close_tracker_process()

    def _receive(self) -> None:
        from echoguide.track.radon import tracking_problem

        for item in self.source.received_volumes():
            if self._stop.is_set():
                break
            problem = tracking_problem(item.volume)
            if problem is not None:  # e.g. a 2-D B-mode image from PLUS: counted and skipped, never fatal
                self.frames_untrackable += 1
                (logger.warning if self.frames_untrackable == 1 else logger.debug)(
                    "volume %d not tracked: %s", int(item.volume.frame_index), problem)
                continue
            t = float(item.received_s) - self._perf0
            for slot in self._volumes.values():
                slot.put((item.volume, t))
            self.frames += 1
            if self.on_volume is not None:
                self.on_volume(item.volume, None, self._unix0 + t)

    def _publish(self, volume, t_s: float) -> None:
        """Both trackers' newest poses (see :meth:`RealtimeServo._publish_state`)."""
        if self.on_state is None:
            return
        state = {"t_s": float(t_s), "acquired_unix_s": self._unix0 + float(t_s),
                 "frame_index": int(volume.frame_index), "source": "openigtlink"}
        inst, target = self._instrument, self._target
        if inst is not None:
            state["instrument"] = {"tip_mm": inst.tip_mm.tolist() if inst.found else None,
                                   "direction": inst.direction.tolist() if inst.found else None,
                                   "status": inst.status}
        if target is not None:
            state["target"] = {"position_mm": target.position_mm.tolist() if target.found else None,
                               "normal": target.normal.tolist() if target.found else None, "status": target.status}
        self.on_state(state)

    def _instrument_step(self, item):
        return self._use_instrument(item, self.instrument_tracker.update(item[0]))

    def _use_instrument(self, item, pose):
        volume, t = item
        self._instrument = pose
        with self._lock:
            self._results.append(("instrument", t, t, time.perf_counter() - self._perf0, pose.found))
        self._publish(volume, t)
        return pose

    def _target_step(self, item, instrument_pose) -> None:
        exclude = instrument_pose if instrument_pose is not None else self._instrument
        self._use_target(item, self.target_tracker.update(item[0], exclude=exclude))

    def _use_target(self, item, pose) -> None:
        volume, t = item
        self._target = pose
        with self._lock:
            self._results.append(("target", t, t, time.perf_counter() - self._perf0, pose.found))
        self._publish(volume, t)

    def metrics(self, *, settle_s: float = 0.0) -> dict:
        """Volume count, skipped volumes, receive-to-pose latency percentiles (ms), found fractions.

        ``frames`` counts the volumes handed to the trackers; ``frames_untrackable`` the received ones
        they cannot search (:func:`echoguide.track.tracking_problem`: 2-D images, volumes under 4 voxels
        on an axis, grey scales with no 0-255 mapping) or that are no Volume at all (the source's
        ``invalid``: int32, several components), which are skipped. ``settle_s`` is accepted for symmetry with :meth:`RealtimeServo.metrics` (no robot: unused).
        """
        with self._lock:
            results = list(self._results)
        lat = _percentiles([1e3 * (r[3] - r[2]) for r in results if r[4]])
        by = {name: _percentiles([1e3 * (r[3] - r[2]) for r in results if r[0] == name and r[4]])
              for name in ("instrument", "target")}
        untrackable = self.frames_untrackable + int(getattr(self.source, "invalid", 0))  # + not even a Volume
        return {"frames": self.frames, "frames_untrackable": untrackable,
                "dropped_volumes": {k: v.overwritten for k, v in self._volumes.items()},
                "latency_ms_median": lat["median"], "latency_ms_p99": lat["p99"], "receive_to_pose_ms": lat,
                "latency_by_tracker_ms": by, "imaging_delay_ms": None, "found_fraction": _found_fractions(results),
                "tip_error_rms_mm": None, "tracker_compute_ms": self._compute_percentiles()}

    def traces(self) -> dict:
        with self._lock:
            results = list(self._results)
        return {"t_s": np.empty(0), "error_mm": np.empty(0), "tip_axis_mm": np.empty(0), "target_axis_mm": np.empty(0),
                "results": np.asarray([r[1:] for r in results], dtype=float).reshape(-1, 4),
                "result_tracker": np.asarray([r[0] for r in results], dtype=object)}
