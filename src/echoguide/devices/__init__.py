"""Device interfaces: what the closed loop needs from a scanner, a robot and an EKG, and nothing more.

Each interface is a small abstract class in a module of its own, with its
contract (units, frames, timing) in its docstring:

- :class:`~echoguide.devices.volume_source.VolumeSource`: volumes with their
  acquisition and arrival times (:class:`SourceFrame`).
- :class:`~echoguide.devices.robot.Robot`: read the wrist state, command a
  wrist force (or :class:`~echoguide.devices.robot.PositionRobot`: command a
  wrist set point that the robot's own controller tracks); its port geometry is a measured calibration
  (:class:`~echoguide.devices.port_kinematics.PortKinematics`, loaded from a
  JSON file by :func:`~echoguide.devices.port_calibration.load_port_calibration`).
- :class:`~echoguide.devices.ekg.EkgSource`: the times of the patient's R-peaks.

Clock. Every time a device reports is in seconds on the *host clock*,
:func:`time.perf_counter` of this process. The loop that uses the devices
calls :meth:`start` on each with the host-clock instant it calls t = 0
(``epoch_s``); a simulated device takes that instant as its simulated time
zero, a real one may ignore it.

Ground truth (what a simulator knows and a real device cannot) never travels
through these interfaces: :attr:`SourceFrame.truth` is passed on, unread, to
displays and metrics (the side channel), and nothing in the loop looks at it.

The simulator implements each: :class:`echoguide.sim.SimulatedSource` and the
real-time :class:`echoguide.runtime.simulated.SimulatedScanner`,
:class:`echoguide.sim.robot.SimulatedPhantom` (paced in real time by
:class:`echoguide.sim.robot.PacedRobot`), :class:`echoguide.sim.ekg.SimulatedEkg`.
OpenIGTLink volumes and recordings implement :class:`VolumeSource` in
:mod:`echoguide.stream.sources`. This package imports numpy, :mod:`echoguide.geometry`
and :mod:`echoguide.volume` only.
"""

from echoguide.devices.ekg import EkgSource
from echoguide.devices.port_calibration import load_port_calibration, save_port_calibration
from echoguide.devices.port_kinematics import PortKinematics
from echoguide.devices.robot import PositionRobot, Robot, RobotLinkError, RobotState
from echoguide.devices.volume_source import SourceFrame, VolumeSource

__all__ = ["EkgSource", "PortKinematics", "load_port_calibration", "save_port_calibration", "PositionRobot", "Robot",
           "RobotLinkError", "RobotState",
           "SourceFrame", "VolumeSource"]
