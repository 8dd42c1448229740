"""The simulated robot: a Phantom-like plant (thesis section 4.2) behind the :class:`~echoguide.devices.Robot` interface.

:class:`SimulatedPhantom` stands in for the thesis' Phantom: a Cartesian point mass with viscous damping per axis, force
saturation and quantised encoders, integrated in fixed sub-steps. With the
thesis' gains (kp = 0.22 N/mm, kd = 0.005 N/(mm/s)) and the default mass the
closed loop is underdamped (zeta ~ 0.35) with its -3 dB point at 7 Hz, as in
Fig. 4.4. It steps in simulated time (:meth:`SimulatedPhantom.advance`);
:class:`PacedRobot` drives it on the host clock for the real-time loop.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from echoguide.devices.port_kinematics import PortKinematics
from echoguide.devices.robot import Robot, RobotState

__all__ = ["SimulatedPhantom", "PacedRobot"]


class SimulatedPhantom(Robot):
    """Point-mass plant per axis: ``m a = F_sat - b v``; encoders quantise the position.

    Parameters
    ----------
    mass_kg : effective moving mass at the wrist.
    damping_N_s_per_m : viscous friction.
    max_force_N : actuator saturation per axis (the Phantom Premium peaks near 8.5 N).
    encoder_mm : position quantisation of the encoders (velocity is differenced from them).
    wrist_mm : initial wrist position.
    substeps : integration sub-steps per :meth:`advance` call.
    command_timeout_s : float, optional
        The robot controller's command watchdog: once this long has passed
        (plant time) since the last :meth:`command_force`, the commanded
        force is dropped and the controller brakes the wrist to rest (a
        velocity-opposing force, within the saturation) until the next
        command. A stalled host (a 188 ms pause of the control loop was
        measured once on the demo's 2-core VM) otherwise leaves the last
        force on the arm: a 28.7 mm tip excursion in that case. Default None:
        no watchdog (offline simulations step in exact periods).
    coulomb_N : dry friction per axis (N), opposing the motion; at rest it holds
        forces up to it (default 0: none). For robustness studies.
    command_delay_s : transport delay of a commanded force before it acts
        (s, plant time; default 0). For robustness studies.
    """

    def __init__(self, *, mass_kg: float = 0.228, damping_N_s_per_m: float = 0.0, max_force_N: float = 8.5,
                 encoder_mm: float = 0.02, wrist_mm=(0.0, 0.0, 0.0), substeps: int = 10,
                 command_timeout_s: float | None = None, coulomb_N: float = 0.0,
                 command_delay_s: float = 0.0) -> None:
        for name, v in (("mass_kg", mass_kg), ("max_force_N", max_force_N)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if damping_N_s_per_m < 0 or encoder_mm < 0:
            raise ValueError("damping_N_s_per_m and encoder_mm must be >= 0")
        if command_timeout_s is not None and not (math.isfinite(command_timeout_s) and command_timeout_s > 0):
            raise ValueError(f"command_timeout_s must be positive or None, got {command_timeout_s}")
        self.command_timeout_s = None if command_timeout_s is None else float(command_timeout_s)
        if not (math.isfinite(coulomb_N) and coulomb_N >= 0 and math.isfinite(command_delay_s)
                and command_delay_s >= 0):
            raise ValueError("coulomb_N and command_delay_s must be >= 0")
        self.coulomb_N = float(coulomb_N)
        self.command_delay_s = float(command_delay_s)
        self._queued: list = []  # (time it acts, force) with a command delay
        self.watchdog_trips = 0
        """How many times the command watchdog took over (counted once per silent interval)."""
        self._t_command_s = 0.0
        self._tripped = False
        self._braking = False
        self.brake_started_s: float | None = None
        """Plant time at which the newest brake (watchdog or :meth:`brake`) took over; None: never."""
        self.mass_kg = float(mass_kg)
        self.damping = float(damping_N_s_per_m)
        self.max_force_N = float(max_force_N)
        self.encoder_mm = float(encoder_mm)
        self.substeps = int(substeps)
        self._x_mm = np.asarray(wrist_mm, dtype=float).reshape(3).copy()
        self._v_mm_s = np.zeros(3)
        self._force = np.zeros(3)
        self._t_s = 0.0
        self._prev_reading: tuple[float, np.ndarray] | None = None

    @property
    def true_wrist_mm(self) -> np.ndarray:
        """The plant's exact position (for experiments; a real robot only has :meth:`read`)."""
        return self._x_mm.copy()

    def read(self) -> RobotState:
        q = self.encoder_mm
        x = np.round(self._x_mm / q) * q if q > 0 else self._x_mm.copy()
        if self._prev_reading is not None and self._t_s > self._prev_reading[0]:
            v = (x - self._prev_reading[1]) / (self._t_s - self._prev_reading[0])
        else:
            v = np.zeros(3)
        self._prev_reading = (self._t_s, x)
        return RobotState(self._t_s, x, v)

    def command_force(self, force_N) -> None:
        f = np.asarray(force_N, dtype=float).reshape(3)
        if not np.all(np.isfinite(f)):
            raise ValueError("force_N must be finite")
        f = np.clip(f, -self.max_force_N, self.max_force_N)
        if self.command_delay_s > 0:
            self._queued.append((self._t_s + self.command_delay_s - 1e-12, f))
        else:
            self._force = f
        self._t_command_s = self._t_s
        self._tripped = False
        self._braking = False

    def brake(self) -> None:
        """Brake the wrist to rest from now until the next :meth:`command_force` (the watchdog's brake).

        A velocity-opposing force within the saturation, that never reverses
        the motion (what a robot controller does when its commands stop).
        """
        if not self._braking:
            self.brake_started_s = self._t_s
        self._braking = True

    def advance(self, dt_s: float) -> None:
        """Integrate the plant over ``dt_s`` (semi-implicit Euler in ``substeps`` steps).

        With a ``command_timeout_s``, the part of the interval after the
        watchdog's deadline is integrated under the braking force instead.
        """
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        while self._queued and self._queued[0][0] <= self._t_s:
            self._force = self._queued.pop(0)[1]
        if self.command_timeout_s is not None and not self._braking and not self._tripped:
            left = self._t_command_s + self.command_timeout_s - self._t_s
            if left < dt_s:
                # The watchdog's deadline falls inside this interval: integrate the commanded force up to
                # it exactly, then brake (not at a substep of the interval: a host-clock interval can be
                # tens of ms long under load, and the brake would start up to a substep early).
                if left > 1e-9:
                    self._integrate(left, self.substeps)
                    dt_s -= left
                self.watchdog_trips += 1
                self._tripped = True
                self.brake_started_s = self._t_s
        self._integrate(dt_s, 0 if (self._braking or self._tripped) else self.substeps)

    def _integrate(self, dt_s: float, n_commanded: int) -> None:
        """``substeps`` semi-implicit Euler steps over ``dt_s``: the first ``n_commanded`` under the commanded
        force, the rest under the watchdog's brake."""
        h = dt_s / self.substeps
        # F [N] = m [kg] a [m/s^2]; positions in mm: a_mm = 1000 F / m - (b / m) v_mm. Per axis on
        # Python floats: this runs at 1 kHz in the control thread, where numpy's per-call overhead on
        # 3-vectors (10 substeps) took 36 us of the 55 us tick, and held the GIL against the trackers.
        g, k = 1000.0 / self.mass_kg, self.damping / self.mass_kg
        f_max = self.max_force_N
        fc = self.coulomb_N
        x, v = self._x_mm.tolist(), self._v_mm_s.tolist()
        for axis, f in enumerate(self._force.tolist()):
            xa, va = x[axis], v[axis]
            for _ in range(n_commanded):
                if fc > 0:
                    if va == 0.0 and abs(f) <= fc:
                        continue  # stuck
                    fric = -fc * math.copysign(1.0, va if va != 0.0 else f)
                    vn = va + h * (g * (f + fric) - k * va)
                    va = 0.0 if (va != 0.0 and vn * va < 0 and abs(f) <= fc) else vn
                else:
                    va += h * (g * f - k * va)
                xa += h * va
            for _ in range(self.substeps - n_commanded):  # watchdog: brake, without reversing
                brake = -min(f_max, abs(va) / (h * g)) * math.copysign(1.0, va)
                va += h * (g * brake - k * va)
                xa += h * va
            x[axis], v[axis] = xa, va
        self._x_mm = np.array(x)
        self._v_mm_s = np.array(v)
        self._t_s += dt_s


class PacedRobot(Robot):
    """A :class:`SimulatedPhantom` in real time: the plant integrates the host clock's elapsed time.

    Each :meth:`read` first advances the plant from where it was to now
    (``time.perf_counter()``), holding the last commanded force over the
    interval (a zero-order hold, as a real amplifier holds it), so the
    plant's time is the host clock's since :meth:`start`; a
    :meth:`command_force` applies from that reading on (the loop commands
    tens of microseconds after it reads). The plant's command watchdog
    therefore sees the real gaps between commands.

    Parameters
    ----------
    plant : SimulatedPhantom
    kinematics : PortKinematics, optional
        The port calibration the loop is to use (a simulated rig's true one).

    Notes
    -----
    :attr:`true_wrist_mm` is ground truth for the simulator's side channel
    (the simulated scanner images the instrument there); the loop uses only
    the :class:`~echoguide.devices.Robot` interface.
    """

    def __init__(self, plant: SimulatedPhantom, *, kinematics: PortKinematics | None = None) -> None:
        if not isinstance(plant, SimulatedPhantom):
            raise TypeError(f"plant must be a SimulatedPhantom, got {type(plant).__name__}")
        self.plant = plant
        self.kinematics = kinematics
        self._lock = threading.Lock()
        self._epoch_s: float | None = None

    @property
    def command_timeout_s(self) -> float | None:
        return self.plant.command_timeout_s

    @property
    def watchdog_trips(self) -> int:
        return self.plant.watchdog_trips

    @property
    def true_wrist_mm(self) -> np.ndarray:
        """The plant's exact wrist position as of its last step (ground truth: simulator side channel)."""
        with self._lock:
            return self.plant.true_wrist_mm

    def start(self, epoch_s: float) -> None:
        """Plant time 0 is host-clock ``epoch_s``; the plant has not moved before it.

        Until the first :meth:`command_force` the arm is held braked (at rest, it stays there), as a
        robot controller holds an arm that was never commanded; its watchdog counts from that command.
        """
        with self._lock:
            self._epoch_s = float(epoch_s)
            self.plant._t_command_s = self.plant._t_s
            self.plant._tripped = True  # braked, not counted: nothing was commanded yet

    def _advance_to_now(self) -> None:
        if self._epoch_s is None:
            raise RuntimeError("PacedRobot.start(epoch_s) was not called")
        dt = (time.perf_counter() - self._epoch_s) - self.plant._t_s
        if dt > 1e-7:
            self.plant.advance(dt)

    def read(self) -> RobotState:
        with self._lock:
            self._advance_to_now()
            s = self.plant.read()
            return RobotState(self._epoch_s + s.t_s, s.wrist_mm, s.velocity_mm_s)

    def command_force(self, force_N) -> None:
        with self._lock:
            self.plant.command_force(force_N)
