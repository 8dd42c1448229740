"""Ultrasound-guided servoing, the pure part: from tracked poses to a wrist force (thesis Eqs. 4.2-4.17).

:class:`UltrasoundServo` holds the state the thesis' control thread holds:
the registration filter fed by instrument poses (Eq. 4.2), the newest target
mapped into the robot frame (Eq. 4.13) with the desired tip-to-target offset,
the port kinematics (Eq. 4.14) and the PD controller (Eq. 4.16). It has no
threads, clocks or sockets: :mod:`echoguide.pipeline` (simulated time) and
:mod:`echoguide.runtime.servo_loop` (real time) call it from their workers,
so both modes run the same algorithm.

An optional motion predictor (issue 6; ``update(t_s, position_mm)`` and
``predict(t_s)`` returning an object with ``position_mm``, ``velocity_mm_s``
and ``valid``) receives every desired tip position stamped with the
acquisition time of its volume; each control step asks it for the tip
position at ``t_now + lead_s``. The horizon is therefore the measured age of
the newest result plus the robot's own response delay, not a constant. Its
velocity goes to the controller as feed-forward, mapped to the wrist
through the port kinematics.

Registration pairs each instrument pose with the robot's wrist position at
the *acquisition time* of its volume (the pipeline keeps the encoder
history), not the wrist position when the result arrives 60 ms later: while
the robot moves, the latter would bias every sample by the distance moved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.robot.control import ControlOutput, PDController, TargetCommand
from echoguide.devices.port_kinematics import PortKinematics
from echoguide.devices.robot import RobotState
from echoguide.robot.registration import RegistrationEstimate, RegistrationFilter

__all__ = ["ServoTarget", "UltrasoundServo"]


@dataclass(frozen=True)
class ServoTarget:
    """The newest desired tip position (robot frame, mm) and where its latency went (s)."""

    tip_mm: np.ndarray
    acquired_s: float
    received_s: float
    tracked_s: float
    valid: bool = True


class UltrasoundServo:
    """Registration, target mapping, port kinematics and PD control for one robot-held instrument.

    Parameters
    ----------
    kinematics : PortKinematics
        Port, shaft length and gimbal roll (robot frame).
    tip_offset_us_mm : (3,) array_like
        Desired tip position relative to the target, in the us frame (mm).
    registration : RegistrationFilter, optional
        Default: the thesis' sigma_t = 1.8 mm, sigma_theta = 1.1 degrees.
    controller : PDController, optional
        Default: the thesis' gains with the default safety limits.
    predictor : object, optional
        Motion predictor (see the module docstring); None: the thesis' PD on
        the newest target.
    lead_s : float
        How far past "now" the predictor is asked (the robot's response delay).
    min_registration_samples : int
        The largest registration cluster must hold this many samples before
        targets are used (until then the robot holds).
    max_missed_targets : int
        Tracking counts as lost after this many consecutive lost target
        results; the controller then holds at the next step. One isolated
        miss (e.g. the shaft's shadow crossing a string) is a dropout: the
        last target stays in use, still bounded by the controller's age
        watchdog. 1 holds on every miss.
    """

    def __init__(self, kinematics: PortKinematics, *, tip_offset_us_mm=(0.0, 0.0, 0.0),
                 registration: RegistrationFilter | None = None, controller: PDController | None = None,
                 predictor=None, lead_s: float = 0.0, min_registration_samples: int = 10,
                 max_missed_targets: int = 2) -> None:
        if not isinstance(kinematics, PortKinematics):
            raise TypeError(f"kinematics must be a PortKinematics, got {type(kinematics).__name__}")
        off = np.asarray(tip_offset_us_mm, dtype=float)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise ValueError(f"tip_offset_us_mm must be a finite 3-vector, got {tip_offset_us_mm!r}")
        if not (math.isfinite(lead_s) and lead_s >= 0):
            raise ValueError(f"lead_s must be >= 0, got {lead_s}")
        if int(min_registration_samples) < 1:
            raise ValueError(f"min_registration_samples must be >= 1, got {min_registration_samples}")
        self.kinematics = kinematics
        self.tip_offset_us_mm = off
        self.registration = registration if registration is not None else RegistrationFilter()
        self.controller = controller if controller is not None else PDController()
        self.predictor = predictor
        self.lead_s = float(lead_s)
        self.min_registration_samples = int(min_registration_samples)
        if int(max_missed_targets) < 1:
            raise ValueError(f"max_missed_targets must be >= 1, got {max_missed_targets}")
        self.max_missed_targets = int(max_missed_targets)
        self._missed = 0
        self._estimate: RegistrationEstimate | None = None
        self._target: ServoTarget | None = None

    # ---- inputs from the trackers

    @property
    def registration_estimate(self) -> RegistrationEstimate | None:
        """The newest estimate of ``robot_from_us`` (None before the first sample)."""
        return self._estimate

    @property
    def registered(self) -> bool:
        return self._estimate is not None and self._estimate.cluster_size >= self.min_registration_samples

    @property
    def target(self) -> ServoTarget | None:
        return self._target

    def add_instrument(self, pose, wrist_mm_at_acquisition) -> RegistrationEstimate | None:
        """Add one tracked instrument pose (Eq. 4.2); ``wrist_mm_at_acquisition`` from the encoder history."""
        if pose is None or not pose.found or pose.us_from_instr is None:
            return self._estimate
        wrist_from_robot = self.kinematics.wrist_from_robot(wrist_mm_at_acquisition)
        self._estimate = self.registration.add_pose(pose.us_from_instr, self.kinematics.instr_from_wrist,
                                                    wrist_from_robot, t_s=getattr(pose, "timestamp_s", None))
        return self._estimate

    def add_target(self, pose, *, received_s: float, tracked_s: float) -> ServoTarget | None:
        """Map a tracked target (us frame) to the desired tip in the robot frame (Eq. 4.13 plus offset).

        A lost target, or one before registration is established, invalidates
        the current target so that the watchdog holds the robot.
        """
        if pose is None or not pose.found or not self.registered:
            self._missed += 1
            if self._missed < self.max_missed_targets and self.registered:
                return self._target  # a dropout: keep the last target (the age watchdog still applies)
            old = self._target
            self._target = None if old is None else ServoTarget(old.tip_mm, old.acquired_s, old.received_s,
                                                                old.tracked_s, valid=False)
            return self._target
        self._missed = 0
        robot_from_us = self._estimate.robot_from_us
        tip_us = np.asarray(pose.position_mm, dtype=float) + self.tip_offset_us_mm
        tip = geometry.apply_transform(robot_from_us, tip_us)
        self._target = ServoTarget(tip, float(pose.timestamp_s), float(received_s), float(tracked_s))
        if self.predictor is not None:
            self.predictor.update(float(pose.timestamp_s), tip)
        return self._target

    def observe_r_peak(self, t_s: float) -> None:
        """Forward an EKG R-peak to the predictor (ignored without one)."""
        if self.predictor is not None:
            self.predictor.observe_r_peak(float(t_s))

    # ---- the 1 kHz step

    def desired_tip(self, t_s: float) -> tuple[np.ndarray, np.ndarray | None] | None:
        """Desired tip position and velocity (robot frame) at control time ``t_s``; None without a target."""
        d = self._desired_tip_state(t_s)
        return None if d is None else d[:2]

    def _desired_tip_state(self, t_s: float):
        """(position, velocity or None, acceleration or None) of the tip (robot frame), or None."""
        tgt = self._target
        if tgt is None or not tgt.valid:
            return None
        if self.predictor is not None:
            pred = self.predictor.predict(t_s + self.lead_s, now_s=t_s)
            if pred.valid:
                acc = getattr(pred, "acceleration_mm_s2", None)
                return (np.asarray(pred.position_mm, dtype=float), np.asarray(pred.velocity_mm_s, dtype=float),
                        None if acc is None else np.asarray(acc, dtype=float))
        return tgt.tip_mm, None, None

    def command(self, t_s: float, state: RobotState) -> ControlOutput:
        """Wrist force for the encoder ``state`` at time ``t_s`` (Eq. 4.17 with the safety limits)."""
        tgt = self._target
        desired = self._desired_tip_state(t_s)
        if desired is None:
            cmd = None if tgt is None else TargetCommand(tgt.tip_mm, tgt.acquired_s, valid=False)
            return self.controller.force(t_s, state.wrist_mm, state.velocity_mm_s, cmd)
        tip, tip_velocity, tip_acceleration = desired
        try:
            wrist = self.kinematics.wrist_for_tip(tip)
        except ValueError:  # a target on the port itself: hold
            return self.controller.force(t_s, state.wrist_mm, state.velocity_mm_s,
                                         TargetCommand(tip, tgt.acquired_s, valid=False))
        wrist_velocity = None
        if tip_velocity is not None:
            # wrist velocity through the port: directional derivative of Eq. 4.14 (central difference, 1 um)
            h = 1e-3
            n = float(np.linalg.norm(tip_velocity))
            if n > 0:
                u = tip_velocity / n
                wrist_velocity = n * (self.kinematics.wrist_for_tip(tip + h * u)
                                      - self.kinematics.wrist_for_tip(tip - h * u)) / (2 * h)
            else:
                wrist_velocity = np.zeros(3)
        wrist_acceleration = None
        if tip_velocity is not None and tip_acceleration is not None:
            # wrist acceleration through the port: second difference of Eq. 4.14 along the tip's local
            # trajectory p + v s + a s^2 / 2 (s = +-1 ms); it holds the port's curvature term (dJ/dt) v
            h = 1e-3
            dp = h * tip_velocity + 0.5 * h * h * tip_acceleration
            dm = -h * tip_velocity + 0.5 * h * h * tip_acceleration
            try:
                wrist_acceleration = (self.kinematics.wrist_for_tip(tip + dp) - 2.0 * wrist
                                      + self.kinematics.wrist_for_tip(tip + dm)) / (h * h)
            except ValueError:
                wrist_acceleration = None
        return self.controller.force(t_s, state.wrist_mm, state.velocity_mm_s,
                                     TargetCommand(wrist, tgt.acquired_s, velocity_mm_s=wrist_velocity,
                                                   acceleration_mm_s2=wrist_acceleration))
