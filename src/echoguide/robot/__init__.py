"""Robot side of ultrasound-guided servoing (thesis chapter 4): registration filter, PD control with
safety limits, motion prediction and the pure servo step.

The robot device interface (:class:`Robot`, :class:`RobotState`) and its port
calibration (:class:`~echoguide.devices.PortKinematics`) live in
:mod:`echoguide.devices` and are re-exported here; the simulated Phantom is
the simulator's (:class:`echoguide.sim.SimulatedPhantom`)."""

from echoguide.devices.port_kinematics import PortKinematics
from echoguide.devices.robot import Robot, RobotState
from echoguide.robot.control import ControlOutput, PDController, TargetCommand, wrist_target_mm
from echoguide.robot.registration import (RegistrationEstimate, RegistrationFilter, TrajectoryRegistrationFilter,
                                         registration_sample)

__all__ = ["ControlOutput", "PDController", "TargetCommand", "wrist_target_mm", "PortKinematics", "Robot",
           "RobotState", "RegistrationEstimate", "RegistrationFilter", "TrajectoryRegistrationFilter",
           "registration_sample"]
