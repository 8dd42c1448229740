"""The simulator as the loop's devices, in real time: a scanner, a robot and an EKG from one servo rig.

:func:`simulated_devices` builds, from a :class:`~echoguide.sim.rigs.ServoRig`:

- :class:`SimulatedScanner`, a :class:`~echoguide.devices.VolumeSource`: the
  rig's scene rendered at the probe's rate on the host clock, with the
  instrument where the simulated robot's wrist truly is, handed out after
  the modelled imaging delay; rendered in the iterating thread or in a
  :class:`~echoguide.runtime.scanner_process.ScannerProcess`;
- a :class:`~echoguide.sim.robot.PacedRobot` around a
  :class:`~echoguide.sim.robot.SimulatedPhantom` whose command watchdog
  brakes it after 25 silent control periods;
- a :class:`~echoguide.sim.ekg.SimulatedEkg` on the rig's R-peaks;
- :class:`TruthMonitor`, the side channel: the tip's error against the true
  target, for metrics and overlays (the loop hands it each 10th control
  step's encoder reading and never reads it back).

All four share simulated time 0 = the loop's clock zero (each device's
``start(epoch_s)``). The coupling between them (the scanner images the
robot's true wrist) stays here, on the simulator's side of the interfaces.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from echoguide.devices.volume_source import SourceFrame, VolumeSource
from echoguide.runtime import scheduling
from echoguide.runtime.workers import usable_cpus
from echoguide.sim.ekg import SimulatedEkg
from echoguide.sim.rigs import ServoRig
from echoguide.sim.robot import PacedRobot, SimulatedPhantom

__all__ = ["SimulatedScanner", "TruthMonitor", "SimulatedDevices", "simulated_devices"]

WATCHDOG_PERIODS = 25
"""The simulated robot brakes once the control loop has been silent for this many control periods."""


class SimulatedScanner(VolumeSource):
    """A servo rig's scene, rendered in real time with the instrument where the simulated robot holds it.

    Volume ``n`` depicts simulated time ``n / rate_hz`` (the loop's clock);
    it is rendered then, with the instrument at the robot's true wrist
    position of that instant, and handed out ``imaging_delay_s`` after it
    (or when rendered, where that takes longer). A scanner that falls more
    than a period behind skips to the present. Each frame carries the
    simulator's truth (:class:`~echoguide.sim.FrameTruth`) on its side channel.

    Parameters
    ----------
    rig : ServoRig
    robot : PacedRobot
        The simulated robot whose true wrist poses the instrument.
    rate_hz, imaging_delay_s : float
        Volume rate and the modelled acquisition-to-arrival delay (s).
    rig_factory : callable, optional
        Render in a child process (:class:`~echoguide.runtime.scanner_process.ScannerProcess`)
        that builds its own copy of the rig with ``rig_factory()`` (picklable;
        it must build the same rig, which :meth:`prepare` checks). None:
        render in the iterating thread, at a lower priority.
    threads : int, optional
        numba threads of the simulator (default: all usable CPUs in a child
        process, all but one, at least 1, in the iterating thread).
    nice : int
        The simulator's lower CPU priority on Linux (nice value, 0-19): it
        stands in for the scanner, a separate machine in real use, and must
        not delay the trackers or the control loop when they need a core.
    """

    def __init__(self, rig: ServoRig, robot: PacedRobot, *, rate_hz: float = 25.0, imaging_delay_s: float = 0.030,
                 rig_factory=None, threads: int | None = None, nice: int = 10) -> None:
        if not isinstance(rig, ServoRig):
            raise TypeError(f"rig must be a ServoRig, got {type(rig).__name__}")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if not (math.isfinite(imaging_delay_s) and imaging_delay_s >= 0):
            raise ValueError(f"imaging_delay_s must be >= 0, got {imaging_delay_s}")
        if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
            raise ValueError(f"simulator threads must be a positive int or None, got {threads!r}")
        if not isinstance(nice, int) or isinstance(nice, bool) or not 0 <= nice <= 19:
            raise ValueError(f"simulator nice must be an int in [0, 19], got {nice!r}")
        if rig_factory is not None and not callable(rig_factory):
            raise TypeError("rig_factory must be callable or None")
        self.rig = rig
        self.robot = robot
        self._rate_hz = float(rate_hz)
        self.imaging_delay_s = float(imaging_delay_s)
        self.rig_factory = rig_factory
        cpus = usable_cpus()
        self.threads = threads if threads is not None else (cpus if rig_factory is not None else max(1, cpus - 1))
        self.nice = nice
        self.process = None
        """The :class:`~echoguide.runtime.scanner_process.ScannerProcess`, once :meth:`prepare` started it."""
        self._epoch_s: float | None = None
        self._closed = threading.Event()
        self._render_lock = threading.Lock()

    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    @property
    def waits_only(self) -> bool:  # in a child process the iterating thread only waits for its volumes
        return self.rig_factory is not None

    def prepare(self):
        """Start the scanner process (with ``rig_factory``) and render volume 0 at the resting wrist; returns it.

        The volume warms up the trackers before the clock starts. Raises
        ValueError when ``rig_factory()`` builds another rig than :attr:`rig`.
        """
        if self.rig_factory is None:
            self.rig.hold(self.rig.placement_for_wrist(self.rig.wrist0_mm, 0.0))
            return self.rig.scene.simulate(0.0, 0).volume
        if self.process is None:
            from echoguide.runtime.scanner_process import ScannerProcess, rig_fingerprint

            process = ScannerProcess(self.rig_factory, nice=self.nice, threads=self.threads).start()
            if process.fingerprint != rig_fingerprint(self.rig):
                fp = process.fingerprint
                process.close()
                raise ValueError(f"rig_factory() builds another rig than the loop's ({fp} != {rig_fingerprint(self.rig)})")
            self.process = process
        return self.process.render(0.0, 0, self.rig.wrist0_mm).volume

    def start(self, epoch_s: float) -> None:
        """Simulated time 0 is host-clock ``epoch_s``."""
        self._epoch_s = float(epoch_s)

    def _now(self) -> float:
        return time.perf_counter() - self._epoch_s

    def __iter__(self):
        if self._epoch_s is None:
            raise RuntimeError("SimulatedScanner.start(epoch_s) was not called")
        if self.rig_factory is not None and self.process is None:
            self.prepare()
        if self.process is None:  # this thread renders: the simulator's kernels are numba's, per calling thread
            import numba

            numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
            scheduling.lower_priority(self.nice)
        period = 1.0 / self._rate_hz
        n = 0
        while not self._closed.is_set():
            t_acq = n * period
            wait = t_acq - self._now()
            if wait > 0 and self._closed.wait(wait):
                return
            if self._now() - t_acq > period:  # fell behind: skip to the present
                n = int(self._now() / period) + 1
                continue
            w = self.robot.true_wrist_mm
            with self._render_lock:
                if self._closed.is_set():
                    return
                if self.process is not None:
                    sim = self.process.render(t_acq, n, w)
                else:
                    self.rig.hold(self.rig.placement_for_wrist(w, t_acq))
                    sim = self.rig.scene.simulate(t_acq, n)
            wait = t_acq + self.imaging_delay_s - self._now()
            if wait > 0 and self._closed.wait(wait):
                return
            yield SourceFrame(sim.volume, sim.truth, acquired_s=self._epoch_s + t_acq, received_s=time.perf_counter())
            n += 1

    def close(self, timeout_s: float = 15.0) -> None:
        """Stop iterating (a render under way finishes first) and stop the scanner process. Idempotent."""
        self._closed.set()
        got = self._render_lock.acquire(timeout=timeout_s)
        try:
            if self.process is not None:
                self.process.close()
                self.process = None
        finally:
            if got:
                self._render_lock.release()


class TruthMonitor:
    """The side channel: the true tip error of a simulated run, from the loop's encoder readings.

    ``on_control(t_s, state)`` (loop time, a :class:`~echoguide.devices.RobotState`)
    records the tip through the rig's true port, the true desired tip (the
    true target plus the offset, through the true registration) and both
    along the target's axis of motion (robot frame). Thread-safe.
    """

    def __init__(self, rig: ServoRig, *, imaging_delay_s: float | None = None, max_samples: int = 360_000) -> None:
        self.rig = rig
        self.imaging_delay_s = imaging_delay_s
        self._trace: collections.deque = collections.deque(maxlen=int(max_samples))
        self._lock = threading.Lock()  # deques cannot be copied while another thread appends

    def on_control(self, t_s: float, state) -> None:
        rig = self.rig
        tip = rig.kinematics.tip_for_wrist(state.wrist_mm)
        want = rig.desired_tip_robot(t_s)
        axis = rig.robot_from_us_at(t_s)[:3, :3] @ rig.motion_axis_us
        with self._lock:
            self._trace.append((t_s, float(np.linalg.norm(tip - want)), float(tip @ axis), float(want @ axis)))

    def _array(self) -> np.ndarray:
        with self._lock:
            return np.asarray(list(self._trace), dtype=float).reshape(-1, 4)

    def overlay(self) -> dict:
        """For the viewer's robot overlay: the newest tip error (mm), or None."""
        with self._lock:
            return {"error_mm": self._trace[-1][1] if self._trace else None}

    def metrics(self, *, window_s: float = 5.0, settle_s: float = 0.0) -> dict:
        """``tip_error_rms_mm`` over the last ``window_s``; ``*_all`` from ``settle_s`` on; ``imaging_delay_ms``."""
        trace = self._array()
        recent = trace[trace[:, 0] >= trace[-1, 0] - window_s, 1] if trace.size else trace[:, 1]
        settled = trace[trace[:, 0] >= settle_s, 1]
        return {"imaging_delay_ms": None if self.imaging_delay_s is None else 1e3 * self.imaging_delay_s,
                "tip_error_rms_mm": float(np.sqrt(np.mean(recent ** 2))) if recent.size else None,
                "tip_error_rms_mm_all": float(np.sqrt(np.mean(settled ** 2))) if settled.size else None,
                "tip_error_max_mm_all": float(settled.max()) if settled.size else None}

    def traces(self) -> dict:
        """``t_s``, ``error_mm``, ``tip_axis_mm``, ``target_axis_mm``: one row per recorded control step."""
        trace = self._array()
        return {"t_s": trace[:, 0], "error_mm": trace[:, 1], "tip_axis_mm": trace[:, 2],
                "target_axis_mm": trace[:, 3]}


@dataclass
class SimulatedDevices:
    """What :func:`simulated_devices` builds: the loop's three devices and the truth monitor."""

    rig: ServoRig
    source: SimulatedScanner
    robot: PacedRobot
    ekg: SimulatedEkg
    monitor: TruthMonitor


def simulated_devices(rig: ServoRig, *, rate_hz: float = 25.0, imaging_delay_s: float = 0.030,
                      control_hz: float = 1000.0, ekg_delay_s: float = 0.0, rig_factory=None,
                      simulator_threads: int | None = None, simulator_nice: int = 10,
                      trace_s: float = 3600.0) -> SimulatedDevices:
    """The simulator standing in for the scanner, the robot and the EKG of the real-time loop.

    The robot's command watchdog brakes it once the loop has been silent for
    :data:`WATCHDOG_PERIODS` control periods (25 ms at 1 kHz; the loop's own
    gaps reach 15-35 ms a few times a minute on 2 cores). ``rig_factory``,
    ``simulator_threads``, ``simulator_nice``: see :class:`SimulatedScanner`;
    ``ekg_delay_s``: the R-peak detection delay; ``trace_s``: how much of the
    truth trace the monitor keeps (s, at a tenth of ``control_hz``).
    """
    plant = SimulatedPhantom(wrist_mm=rig.wrist0_mm, command_timeout_s=WATCHDOG_PERIODS / control_hz)
    robot = PacedRobot(plant, kinematics=rig.kinematics)
    source = SimulatedScanner(rig, robot, rate_hz=rate_hz, imaging_delay_s=imaging_delay_s, rig_factory=rig_factory,
                              threads=simulator_threads, nice=simulator_nice)
    peaks = rig.r_peaks_s if rig.r_peaks_s is not None else np.empty(0)
    ekg = SimulatedEkg(peaks, delay_s=ekg_delay_s)
    monitor = TruthMonitor(rig, imaging_delay_s=imaging_delay_s, max_samples=int(trace_s * control_hz / 10))
    return SimulatedDevices(rig, source, robot, ekg, monitor)
