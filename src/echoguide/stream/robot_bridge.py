"""A robot over OpenIGTLink: wrist set points out as TRANSFORM, the current pose read back.

The arrangement of SlicerIGT and ROS-IGTL-Bridge robot set-ups: the robot's
controller (a ROS node, a vendor's server) listens on an OpenIGTLink port;
echoguide connects, streams the wrist set point as a ``TRANSFORM`` named
``TargetPose`` at the control rate and reads the robot's ``TRANSFORM`` named
``CurrentPose`` back. Both carry the robot base frame in mm (no RAS/LPS
flip: it is the robot's frame, not a patient's), the translation being the
wrist position; the rotation of ``TargetPose`` is the instrument's through
the port where the calibration is known (identity otherwise), that of
``CurrentPose`` is not used.

Safety is the robot's: when set points stop arriving (the link drops, or
echoguide stalls) its controller must brake the wrist within its watchdog
interval (:mod:`echoguide.runtime.sim_robot_server` does, within 25 ms).
On this side, :meth:`IgtlRobot.read` raises
:class:`~echoguide.devices.RobotLinkError` once no pose arrived for
``stale_after_s``, which stops the loop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import urllib.parse

import numpy as np

from echoguide.devices.port_kinematics import PortKinematics
from echoguide.devices.robot import PositionRobot, RobotLinkError, RobotState
from echoguide.stream.codec import DEFAULT_PORT, TransformMessage
from echoguide.stream.transport import IgtlClient

logger = logging.getLogger(__name__)

__all__ = ["IgtlRobot", "TARGET_POSE_DEVICE", "CURRENT_POSE_DEVICE", "parse_robot_spec"]

TARGET_POSE_DEVICE = "TargetPose"
"""Device name of the wrist set points echoguide sends."""

CURRENT_POSE_DEVICE = "CurrentPose"
"""Device name of the wrist pose the robot reports."""


def parse_robot_spec(spec: str) -> tuple[str, int]:
    """``igtl://HOST:PORT`` -> (host, port); the port defaults to 18944."""
    u = urllib.parse.urlsplit(spec)
    if u.scheme != "igtl" or u.query or u.path not in ("", "/"):
        raise ValueError(f"robot must be igtl://HOST:PORT, got {spec!r}")
    try:
        port = u.port
    except ValueError as exc:
        raise ValueError(f"{spec!r}: invalid port ({exc})") from None
    return u.hostname or "127.0.0.1", DEFAULT_PORT if port is None else port


class IgtlRobot(PositionRobot):
    """A position-commanded robot reached over OpenIGTLink (see the module docstring).

    Parameters
    ----------
    host, port : the robot's OpenIGTLink server.
    kinematics : PortKinematics, optional
        The port calibration (orientation of the set points; the loop's servo
        uses the same).
    stale_after_s : float
        :meth:`read` raises :class:`~echoguide.devices.RobotLinkError` once no
        pose arrived for this long (after the first one).
    **transport_kw
        Passed to :class:`~echoguide.stream.transport.IgtlClient` (reconnect backoff, timeouts).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, kinematics: PortKinematics | None = None,
                 stale_after_s: float = 0.1, target_device: str = TARGET_POSE_DEVICE,
                 current_device: str = CURRENT_POSE_DEVICE, **transport_kw) -> None:
        if not (math.isfinite(stale_after_s) and stale_after_s > 0):
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s}")
        if kinematics is not None and not isinstance(kinematics, PortKinematics):
            raise TypeError(f"kinematics must be a PortKinematics or None, got {type(kinematics).__name__}")
        self.kinematics = kinematics
        self.stale_after_s = float(stale_after_s)
        self.target_device = target_device
        self.current_device = current_device
        self._lock = threading.Lock()
        self._poses: list[tuple[float, np.ndarray]] = []  # the newest two (host clock, wrist mm)
        self._first = threading.Event()
        self.poses_received = 0
        self.commands_sent = 0
        self._client = IgtlClient(host, port, on_message=self._on_message, **transport_kw)
        self.host, self.port = host, port

    def _on_message(self, conn, msg) -> None:
        if not isinstance(msg, TransformMessage) or msg.device_name != self.current_device:
            return
        w = np.asarray(msg.matrix[:3, 3], dtype=float)
        if not np.all(np.isfinite(w)):
            logger.warning("robot sent a non-finite %s; ignored", self.current_device)
            return
        t = conn.last_bytes_s or time.perf_counter()
        with self._lock:
            self._poses = [*self._poses[-1:], (t, w)]
            self.poses_received += 1
        self._first.set()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait (bounded) until connected and the robot reported its pose once."""
        return self._client.wait_connected(timeout_s) and self._first.wait(timeout_s)

    def start(self, epoch_s: float) -> None:
        """Wait up to 5 s for the robot's first pose; RobotLinkError if none came."""
        if not self.wait_ready(5.0):
            raise RobotLinkError(f"robot at igtl://{self.host}:{self.port} sent no {self.current_device} within 5 s")

    def read(self) -> RobotState:
        with self._lock:
            poses = list(self._poses)
        if not poses:
            raise RobotLinkError(f"robot at igtl://{self.host}:{self.port} has sent no pose")
        t, w = poses[-1]
        age = time.perf_counter() - t
        if age > self.stale_after_s:
            raise RobotLinkError(f"robot at igtl://{self.host}:{self.port} silent for {1e3 * age:.0f} ms")
        if len(poses) == 2 and t > poses[0][0]:
            v = (w - poses[0][1]) / (t - poses[0][0])
        else:
            v = np.zeros(3)
        return RobotState(t, w.copy(), v)

    def command_wrist(self, wrist_mm, velocity_mm_s=None) -> None:
        w = np.asarray(wrist_mm, dtype=float).reshape(3)
        if not np.all(np.isfinite(w)):
            raise ValueError("wrist_mm must be finite")
        if self.kinematics is not None:
            try:
                m = self.kinematics.robot_from_wrist(w)
            except ValueError:  # the set point on the port itself: translation only
                m = np.eye(4)
                m[:3, 3] = w
        else:
            m = np.eye(4)
            m[:3, 3] = w
        self._client.post(TransformMessage(device_name=self.target_device, matrix=m, timestamp_s=time.time()))
        self.commands_sent += 1

    def close(self) -> None:
        self._client.close()
