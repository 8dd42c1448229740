"""The closed loop in real time, on the device interfaces only: volumes in, poses, 1 kHz wrist forces out.

:class:`RealtimeServo` runs the thesis' structure (section 4.2) with threads
around one :class:`~echoguide.robot.servo.UltrasoundServo`: volumes from a
:class:`~echoguide.devices.VolumeSource`, the instrument and target trackers
on each newest volume, and a control thread that reads a
:class:`~echoguide.devices.Robot`, polls an :class:`~echoguide.devices.EkgSource`
and commands the wrist force. It does not know whether its devices are real
or simulated; the simulator's are built by
:func:`echoguide.runtime.simulated.simulated_devices`. What was measured
about this topology on a 2-core machine (latencies, scheduling, stalls) is
in ``docs/runtime.md``.
"""

from __future__ import annotations

import collections
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from echoguide import geometry
from echoguide.devices.ekg import EkgSource
from echoguide.devices.robot import PositionRobot, Robot
from echoguide.devices.volume_source import VolumeSource
from echoguide.robot.servo import UltrasoundServo
from echoguide.runtime import scheduling
from echoguide.runtime.workers import ThreadedLoop, default_parallel, found_fractions, percentiles, usable_cpus

logger = logging.getLogger(__name__)

__all__ = ["RealtimeServo", "LoopMonitor"]

SWITCH_INTERVAL_S = 0.0005
"""The process' GIL switch interval while the loop runs (the default 5 ms would let a thread wait that long)."""


class LoopMonitor(Protocol):
    """A side channel that watches the loop (a simulator's ground truth); the loop never reads it back.

    ``on_control(t_s, state)`` is called from the control thread every 10th
    step (loop time, the :class:`~echoguide.devices.RobotState` just read:
    keep it fast); ``metrics(window_s=, settle_s=)`` adds figures to
    :meth:`RealtimeServo.metrics`, ``traces()`` arrays to
    :meth:`RealtimeServo.traces`, ``overlay()`` fields to the robot overlay.
    """

    def on_control(self, t_s: float, state) -> None: ...

    def metrics(self, *, window_s: float, settle_s: float) -> dict: ...

    def traces(self) -> dict: ...

    def overlay(self) -> dict: ...


class RealtimeServo(ThreadedLoop):
    """The servo in real time: an acquisition thread, tracking worker(s), a control thread.

    Parameters
    ----------
    source : VolumeSource
        Volumes of the instrument and the target (us frame).
    robot : Robot or PositionRobot
        The arm holding the instrument; ``servo.kinematics`` is its port
        calibration. A :class:`~echoguide.devices.Robot` gets the PD
        controller's wrist force; a :class:`~echoguide.devices.PositionRobot`
        the wrist set point that force servos toward (its own controller
        tracks it).
    ekg : EkgSource or None
        R-peaks for the motion predictor (None: none).
    servo : UltrasoundServo
        Registration, target mapping, prediction and PD control (pure).
    instrument_tracker, target_tracker
        ``update(volume)``, ``update(volume, exclude=instrument_pose)``, ``reset()``;
        picklable with ``tracker_process``.
    control_hz : float
        Rate of the control thread (Hz).
    monitor : LoopMonitor, optional
        Side channel (ground truth) for metrics and overlays.
    on_volume : callable, optional
        ``on_volume(volume, truth, acquired_unix_s)``, from the acquisition
        thread, for each volume handed to the trackers (``truth`` is the
        frame's side channel, passed on unread).
    on_state : callable, optional
        ``on_state(dict)``, from the tracking thread(s), after each pose: both
        trackers' newest poses and the robot overlay in the us frame (the
        schema of :mod:`echoguide.web.hub`).
    history_s : float
        Encoder history kept to pair each instrument pose with the wrist
        position at its volume's acquisition (s).
    trace_s : float
        How many seconds of per-result latency records :meth:`metrics` keeps.
    parallel_trackers : bool, optional
        One worker per tracker on each newest volume (the target then
        excludes the newest instrument pose known, from an earlier volume),
        or one worker running the instrument tracker, then the target
        tracker with that volume's pose excluded. Default: parallel with
        ``tracker_process``, and with threads only on 4 or more usable CPUs.
    tracker_process : bool
        Run the trackers in child processes
        (:class:`~echoguide.runtime.tracker_process.TrackerProcess`, own GIL);
        the main module must then be import-safe, as for any spawned process.
    warm_up : Volume or callable, optional
        With ``tracker_process``: a volume (or a function returning one) the
        tracker processes track once before the clock starts.
    control_priority : int
        On Linux, the control thread asks for ``SCHED_FIFO`` at this priority
        (1-99; 0: never) and keeps the normal policy where refused.
    tracking_priority : int
        With ``tracker_process`` on Linux: the tracker processes' main
        threads, the threads feeding them and the acquisition thread (when
        the source only waits, ``source.waits_only``) ask for ``SCHED_FIFO``
        at this priority, below ``control_priority`` (0: never).

    Contract
    --------
    - Clock: loop time ``t = time.perf_counter() - epoch``; :meth:`start`
      sets ``epoch`` and calls ``start(epoch)`` on the robot, the EKG and the
      source. Device times (host clock) are converted to loop time on arrival.
    - Acquisition thread (``echoguide-acquire``): iterates the source; each
      volume is stamped ``acquired`` (the instant it depicts:
      ``SourceFrame.acquired_s``, else its arrival) and ``received`` (its
      arrival), restamped with ``acquired`` on the loop clock where its own
      timestamp differs, and put into the trackers' newest-value slots
      (:class:`~echoguide.runtime.slots.LatestSlot`; nothing queues, skipped
      volumes are counted in ``dropped_volumes``).
    - Tracking worker(s) (``echoguide-track``, or ``-instrument`` and
      ``-target``): each pose goes to the servo (an instrument pose with the
      encoder reading at its volume's acquisition), stamped ``published``.
    - Control thread (``echoguide-control``): every ``1 / control_hz`` s it
      polls the EKG, reads the robot, asks the servo for the force and
      commands it (a force, or a position robot's wrist set point), all
      under one lock that the tracking workers take only for their short
      servo calls. A late step is counted (``control_overruns``); more than
      50 ms behind, the schedule restarts from now. On :meth:`stop` it
      commands zero force (a position robot: to stay at its last reading).
    - The loop reads no ground truth: ``SourceFrame.truth`` goes to
      ``on_volume`` unread; the monitor only receives.
    - :meth:`start` moves every object alive to the garbage collector's
      permanent generation (a full collection of them held the GIL for
      ~85 ms) and sets the GIL switch interval to 0.5 ms;
      :meth:`stop` restores both, stops the threads, the tracker processes
      and closes the source and the EKG.
    - A thread that raises stops the loop (and with it the robot's
      commands: its watchdog brakes it); :attr:`failed` holds the exception.
    """

    def __init__(self, source: VolumeSource, robot: Robot, ekg: EkgSource | None = None, *, servo: UltrasoundServo,
                 instrument_tracker, target_tracker, control_hz: float = 1000.0,
                 monitor: LoopMonitor | None = None, on_volume: Callable | None = None,
                 on_state: Callable | None = None, history_s: float = 2.0, trace_s: float = 3600.0,
                 parallel_trackers: bool | None = None, tracker_process: bool = False, warm_up=None,
                 control_priority: int = 10, tracking_priority: int = 5) -> None:
        if not isinstance(source, VolumeSource):
            raise TypeError(f"source must be a VolumeSource, got {type(source).__name__}")
        if not isinstance(robot, (Robot, PositionRobot)):
            raise TypeError(f"robot must be a Robot or a PositionRobot, got {type(robot).__name__}")
        if ekg is not None and not isinstance(ekg, EkgSource):
            raise TypeError(f"ekg must be an EkgSource or None, got {type(ekg).__name__}")
        if not isinstance(servo, UltrasoundServo):
            raise TypeError(f"servo must be an UltrasoundServo, got {type(servo).__name__}")
        if not (math.isfinite(control_hz) and control_hz > 0):
            raise ValueError(f"control_hz must be positive, got {control_hz}")
        if not isinstance(control_priority, int) or not 0 <= control_priority <= 99:
            raise ValueError(f"control_priority must be an int in [0, 99], got {control_priority!r}")
        if not isinstance(tracking_priority, int) or not 0 <= tracking_priority < max(control_priority, 1):
            raise ValueError("tracking_priority must be an int in [0, control_priority) "
                             f"(got {tracking_priority!r}, control_priority {control_priority})")
        self.source = source
        self.robot = robot
        self._position_robot = isinstance(robot, PositionRobot)
        self.ekg = ekg
        self.servo = servo
        self.instrument_tracker = instrument_tracker
        self.target_tracker = target_tracker
        self.control_hz = float(control_hz)
        self.monitor = monitor
        self.on_volume = on_volume
        self.on_state = on_state
        self.parallel_trackers = default_parallel(parallel_trackers, tracker_process, usable_cpus())
        self.control_priority = control_priority
        self.control_real_time = False  # whether the control thread got SCHED_FIFO
        self._warm_up = warm_up
        self._switch_interval_s = None  # the process' GIL switch interval before start()
        self._lock = threading.Lock()  # servo + robot
        self._init_threads(tracker_process, tracking_priority)
        self._volumes, self._trackers = self._tracking_workers(self.parallel_trackers, self._instrument_step,
                                                               self._target_step)
        self._instrument = None
        self._target = None
        self._state = None  # the newest robot reading (control thread)
        self._epoch_s = time.perf_counter()
        n_hist = max(1, int(history_s * control_hz))
        self._hist_t = np.full(n_hist, -np.inf)
        self._hist_w = np.zeros((n_hist, 3))
        self._hist_i = 0
        self._metrics_lock = threading.Lock()
        # per pose result: (tracker, acquired_s, received_s, published_s, found); bounded (2 per volume at 25 Hz)
        self._results: collections.deque = collections.deque(maxlen=max(1, int(trace_s * 25.0 * 2)))
        self.frames = 0
        self.r_peaks = 0  # R-peaks the EKG source reported
        self.control_overruns = 0
        self.control_missed_steps = 0  # steps begun a whole control period or more late
        self.control_step_max_s = 0.0
        self.t0_unix_s = math.nan

    # -- clock
    def now(self) -> float:
        """Loop time (s): the host clock since :meth:`start`."""
        return time.perf_counter() - self._epoch_s

    def start(self) -> "RealtimeServo":
        """Start the tracker processes (with ``tracker_process``; a few seconds), the devices and the threads."""
        try:
            if self.tracker_process:
                warm_up = self._warm_up() if callable(self._warm_up) else self._warm_up
                self._start_tracker_process(warm_up)
        except BaseException:
            self.source.close()
            raise
        self._freeze_heap()  # before the clock starts: it takes tens of milliseconds, the robot would wait
        self._epoch_s = time.perf_counter()
        self.t0_unix_s = time.time()
        for device in (self.robot, self.ekg, self.source):
            if device is not None:
                device.start(self._epoch_s)
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._start_threads((("acquire", self._acquire), *self._trackers, ("control", self._control)), freeze=False)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the threads (the robot is left with zero force), the tracker processes, the source and the EKG."""
        self._stop.set()
        self.source.close()  # wakes an acquisition thread waiting for a volume
        for slot in self._volumes.values():
            slot.close()
        self._join_threads(timeout_s)
        if self._switch_interval_s is not None:
            sys.setswitchinterval(self._switch_interval_s)
            self._switch_interval_s = None
        self._close_tracker_process()
        if self.ekg is not None:
            self.ekg.close()
        if self._position_robot:
            self.robot.close()

    def _wrist_at(self, t_s: float) -> np.ndarray:
        with self._lock:
            i = int(np.argmin(np.abs(self._hist_t - t_s)))
            return self._hist_w[i].copy()

    def _acquire(self) -> None:
        if self.tracker_process and self.tracking_priority > 0 and self.source.waits_only:
            scheduling.real_time(self.tracking_priority)  # this thread only waits and hands volumes on
        for frame in self.source:
            if self._stop.is_set():
                break
            t_recv = (time.perf_counter() if frame.received_s is None else float(frame.received_s)) - self._epoch_s
            t_acq = t_recv if frame.acquired_s is None else float(frame.acquired_s) - self._epoch_s
            volume = frame.volume
            if abs(volume.timestamp_s - t_acq) > 1e-6:  # the servo and the predictor work on the loop clock
                volume = volume.with_voxels(volume.voxels, timestamp_s=t_acq)
            item = (volume, frame.truth, t_acq, t_recv)
            for slot in self._volumes.values():
                slot.put(item)
            self.frames += 1
            if self.on_volume is not None:
                self.on_volume(volume, frame.truth, self.t0_unix_s + t_acq)

    def _instrument_step(self, item):
        return self._use_instrument(item, self.instrument_tracker.update(item[0]))

    def _use_instrument(self, item, pose):
        volume, _, t_acq, t_recv = item
        self._instrument = pose
        w = self._wrist_at(t_acq)
        with self._lock:
            self.servo.add_instrument(pose, w)
        with self._metrics_lock:
            self._results.append(("instrument", t_acq, t_recv, self.now(), pose.found))
        self._publish_state(volume, t_acq)
        return pose

    def _target_step(self, item, instrument_pose) -> None:
        exclude = instrument_pose if instrument_pose is not None else self._instrument
        self._use_target(item, self.target_tracker.update(item[0], exclude=exclude))

    def _use_target(self, item, pose) -> None:
        volume, _, t_acq, t_recv = item
        self._target = pose
        t_done = self.now()
        with self._lock:
            self.servo.add_target(pose, received_s=t_recv, tracked_s=t_done)
        with self._metrics_lock:
            self._results.append(("target", t_acq, t_recv, t_done, pose.found))
        self._publish_state(volume, t_acq)

    def _publish_state(self, volume, t_acq) -> None:
        """Report the newest poses of both trackers in the us frame (the schema of :mod:`echoguide.web.hub`).

        Each state carries both, so a viewer that keeps one state per frame
        never loses one overlay when the other tracker publishes. The robot
        overlay is the newest encoder reading through the estimated
        registration.
        """
        if self.on_state is None:
            return
        with self._lock:
            reading = self._state
            est = self.servo.registration_estimate
            registered = self.servo.registered
        inst, target = self._instrument, self._target
        state = {"t_s": float(t_acq), "acquired_unix_s": self.t0_unix_s + float(t_acq),
                 "frame_index": int(volume.frame_index), "source": "pipeline", "registered": registered}
        if inst is not None:
            state["instrument"] = {"tip_mm": None if not inst.found else inst.tip_mm.tolist(),
                                   "direction": None if not inst.found else inst.direction.tolist(),
                                   "status": inst.status}
        if target is not None:
            state["target"] = {"position_mm": target.position_mm.tolist() if target.found else None,
                               "normal": target.normal.tolist() if target.found else None,
                               "status": target.status}
        if est is not None and reading is not None:
            kin = self.servo.kinematics
            us_from_robot = geometry.invert_transform(est.robot_from_us)
            tip_us = geometry.apply_transform(us_from_robot, kin.tip_for_wrist(reading.wrist_mm))
            robot = {"port_mm": geometry.apply_transform(us_from_robot, kin.port_mm).tolist(),
                     "tip_mm": tip_us.tolist(), "error_mm": None,
                     "status": "registered" if registered else "registering"}
            if self.monitor is not None:
                robot.update(self.monitor.overlay())
            state["robot"] = robot
        self.on_state(state)

    def _control(self) -> None:
        if self.control_priority > 0:
            self.control_real_time = scheduling.real_time(self.control_priority)
        dt = 1.0 / self.control_hz
        next_t = self.now()
        last = next_t
        k = 0
        monitor, ekg, epoch, position = self.monitor, self.ekg, self._epoch_s, self._position_robot
        while not self._stop.is_set():
            next_t += dt
            wait = next_t - self.now()
            if wait > 0:
                time.sleep(wait)
            else:
                self.control_overruns += 1
                if wait < -dt:  # a whole period late: a step missed, not only begun a few microseconds late
                    self.control_missed_steps += 1
                if self.control_real_time:  # a real-time thread that never sleeps would starve its CPU
                    time.sleep(1e-5)
                if wait < -0.05:  # far behind (process stalled): resynchronise
                    next_t = self.now()
            t = self.now()
            step = t - last
            last = t
            if step > self.control_step_max_s:
                self.control_step_max_s = step
            peaks = ekg.poll() if ekg is not None else ()
            with self._lock:
                for p in peaks:
                    self.servo.observe_r_peak(p - epoch)
                    self.r_peaks += 1
                state = self.robot.read()
                out = self.servo.command(t, state)
                if position:
                    self.robot.command_wrist(out.wrist_goal_mm, out.wrist_goal_velocity_mm_s)
                else:
                    self.robot.command_force(out.force_N)
                self._state = state
                i = self._hist_i % self._hist_t.size
                self._hist_t[i] = t
                self._hist_w[i] = state.wrist_mm
                self._hist_i += 1
            k += 1
            if monitor is not None and k % 10 == 0:
                monitor.on_control(t, state)
        with self._lock:  # stopping: no force left on the robot (a position robot stays where it is)
            if not position:
                self.robot.command_force(np.zeros(3))
            elif self._state is not None:
                self.robot.command_wrist(self._state.wrist_mm, np.zeros(3))

    def metrics(self, *, window_s: float = 5.0, settle_s: float = 0.0) -> dict:
        """Snapshot of the run so far.

        ``latency_ms_median`` / ``latency_ms_p99``: from a volume's acquisition
        (the instant it depicts, or its arrival where the source cannot tell)
        to a pose computed from it being available to the control loop, over
        every pose result of both trackers; ``receive_to_pose_ms``: the same
        from the volume's arrival in echoguide (the software's own share);
        ``latency_by_tracker_ms``: per tracker. ``control_step_max_ms``: the
        longest interval between two control steps (a stalled loop);
        ``control_real_time`` / ``tracking_real_time``: whether the control
        thread, and the tracker processes with their feeding thread, run
        under ``SCHED_FIFO``; ``robot_watchdog_trips``: the robot's own count
        (None: not reported); ``ekg_r_peaks``: R-peaks the EKG source reported. ``tracker_compute_ms``: with
        ``tracker_process``, each tracker's own time per volume in its
        process (median, p99), else None. The monitor adds its figures (a
        simulated run: ``imaging_delay_ms``, ``tip_error_rms_mm`` over the
        last ``window_s``, ``tip_error_rms_mm_all`` / ``tip_error_max_mm_all``
        from ``settle_s`` on); without one they are None.
        """
        with self._metrics_lock:
            results = list(self._results)
        acq = [1e3 * (r[3] - r[1]) for r in results if r[4]]
        recv = [1e3 * (r[3] - r[2]) for r in results if r[4]]
        by = {name: percentiles([1e3 * (r[3] - r[1]) for r in results if r[0] == name and r[4]])
              for name in ("instrument", "target")}
        a = percentiles(acq)
        m = {"frames": self.frames,
             "dropped_volumes": {k: v.overwritten for k, v in self._volumes.items()},
             "latency_ms_median": a["median"], "latency_ms_p99": a["p99"],
             "receive_to_pose_ms": percentiles(recv), "latency_by_tracker_ms": by,
             "imaging_delay_ms": None, "found_fraction": found_fractions(results),
             "tip_error_rms_mm": None, "tip_error_rms_mm_all": None, "tip_error_max_mm_all": None,
             "registered": bool(self.servo.registered),
             "control_overruns": self.control_overruns, "control_missed_steps": self.control_missed_steps,
             "control_step_max_ms": 1e3 * self.control_step_max_s,
             "control_real_time": self.control_real_time,
             "tracking_real_time": self.tracking_real_time,
             "robot_watchdog_trips": self.robot.watchdog_trips, "ekg_r_peaks": self.r_peaks,
             "tracker_compute_ms": self._compute_percentiles()}
        if self.monitor is not None:
            m.update(self.monitor.metrics(window_s=window_s, settle_s=settle_s))
        return m

    def traces(self) -> dict:
        """The run's logs as arrays, for plots and reports.

        ``t_s``, ``error_mm``, ``tip_axis_mm``, ``target_axis_mm``: from the
        monitor (every 10th control step; empty without one); ``results``:
        one row per pose result, columns (acquired_s, received_s,
        published_s, found) and ``result_tracker`` (its tracker's name).
        """
        with self._metrics_lock:
            results = list(self._results)
        out = {"t_s": np.empty(0), "error_mm": np.empty(0), "tip_axis_mm": np.empty(0), "target_axis_mm": np.empty(0)}
        if self.monitor is not None:
            out.update(self.monitor.traces())
        out["results"] = np.asarray([r[1:] for r in results], dtype=float).reshape(-1, 4)
        out["result_tracker"] = np.asarray([r[0] for r in results], dtype=object)
        return out
