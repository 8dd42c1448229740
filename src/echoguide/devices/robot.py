"""The robot interface: a force-controlled arm holding the instrument through a port (thesis section 4.2).

The closed loop (:class:`echoguide.runtime.servo_loop.RealtimeServo`) reads
the wrist state and commands a wrist force at 1 kHz; the instrument's pose
follows from the wrist through the port, whose geometry is the robot's
calibration (:attr:`Robot.kinematics`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from echoguide.devices.port_kinematics import PortKinematics

__all__ = ["RobotState", "Robot", "PositionRobot", "RobotLinkError"]


@dataclass(frozen=True)
class RobotState:
    """Wrist position (mm) and velocity (mm/s) in the robot base frame, read at ``t_s``.

    ``t_s``: when the reading was taken, on the robot's clock (the host clock,
    ``time.perf_counter()``, for a robot driven in real time; simulated time for
    a plant stepped offline).
    """

    t_s: float
    wrist_mm: np.ndarray
    velocity_mm_s: np.ndarray

    @property
    def robot_from_wrist(self) -> np.ndarray:
        """4x4 wrist pose (translation only: the port sets the instrument's orientation)."""
        m = np.eye(4)
        m[:3, 3] = self.wrist_mm
        return m


class Robot(ABC):
    """A force-controlled robot arm: read the wrist state, command a wrist force.

    Contract
    --------
    - Frames and units: positions in mm, velocities in mm/s, forces in N,
      all in the robot's base frame (the frame of :attr:`kinematics`).
    - :meth:`read` returns the newest encoder reading without waiting for a
      new one; :meth:`command_force` sets the force held until the next
      command. Both are called from the loop's control thread at its rate
      (1 kHz) and must return within a small fraction of a period.
    - Safety belongs to the robot's own controller: a robot that receives
      no command for its watchdog interval brakes the wrist to rest by
      itself (:attr:`watchdog_trips` counts how often; None: not reported).
    - :meth:`start` is called once before the first command, with the loop's
      clock zero on the host clock (``time.perf_counter()``, s).
    """

    kinematics: PortKinematics | None = None
    """The port calibration (port position, shaft length, gimbal roll), robot frame; None: not known here."""

    @abstractmethod
    def read(self) -> RobotState:
        """Current wrist state (encoder readings)."""

    @abstractmethod
    def command_force(self, force_N: np.ndarray) -> None:
        """Set the wrist force (N, robot base frame) until the next command."""

    watchdog_trips: int | None = None
    """How often the robot's command watchdog braked it (None: the robot does not say)."""

    def start(self, epoch_s: float) -> None:
        """The loop's clock starts at host-clock ``epoch_s`` (s); default: nothing to do."""


class RobotLinkError(RuntimeError):
    """The robot cannot be read or commanded (its link is down or it stopped answering)."""


class PositionRobot(ABC):
    """A position-commanded robot arm: read the wrist state, command the wrist set point its controller tracks.

    The variant of :class:`Robot` for arms with their own servo controller
    (most surgical and research robots behind OpenIGTLink or ROS): the loop
    sends where the wrist should be, the robot's controller gets it there.

    Contract
    --------
    - Frames and units as for :class:`Robot` (mm, mm/s, robot base frame).
    - :meth:`command_wrist` is called from the loop's control thread at its
      rate (1 kHz) with the newest set point and never blocks (a link
      sends the newest set point, replacing an unsent one).
    - :meth:`read` returns the newest reading without waiting; it raises
      :class:`RobotLinkError` when the robot has not reported for longer
      than its link allows (the loop then stops, and the robot's own
      watchdog, which must brake the wrist when set points stop arriving,
      stops the arm).
    - :meth:`start` as for :class:`Robot`; :meth:`close` releases the link.
    """

    kinematics: PortKinematics | None = None
    """The port calibration, robot frame; None: not known here."""

    watchdog_trips: int | None = None
    """How often the robot's watchdog braked it (None: the robot does not say)."""

    @abstractmethod
    def read(self) -> RobotState:
        """Current wrist state; raises :class:`RobotLinkError` when the robot has gone silent."""

    @abstractmethod
    def command_wrist(self, wrist_mm: np.ndarray, velocity_mm_s: np.ndarray | None = None) -> None:
        """Set the wrist set point (mm) and its feed-forward velocity (mm/s), robot base frame."""

    def start(self, epoch_s: float) -> None:
        """The loop's clock starts at host-clock ``epoch_s`` (s); default: nothing to do."""

    def close(self) -> None:
        """Release the link. Idempotent."""
