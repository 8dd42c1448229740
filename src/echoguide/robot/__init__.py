"""Robot side of ultrasound-guided servoing (thesis chapter 4): registration filter, port kinematics,
PD control with safety limits, and a simulated Phantom-like robot."""

from echoguide.robot.control import ControlOutput, PDController, TargetCommand, wrist_target_mm
from echoguide.robot.plant import Robot, RobotState, SimulatedPhantom
from echoguide.robot.registration import (RegistrationEstimate, RegistrationFilter, TrajectoryRegistrationFilter,
                                         registration_sample)

__all__ = ["ControlOutput", "PDController", "TargetCommand", "wrist_target_mm", "Robot", "RobotState",
           "SimulatedPhantom", "RegistrationEstimate", "RegistrationFilter", "TrajectoryRegistrationFilter",
           "registration_sample"]
