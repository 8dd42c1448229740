"""Port kinematics of an instrument held by the robot wrist through a port (thesis Eqs. 4.2, 4.14, 4.15).

The instrument is a straight shaft of length ``L`` from its tip to the wrist
connection, and passes through a fixed port (a sliding ball joint standing
in for the heart wall). Given the wrist position ``w`` (robot frame, from the
encoders, Eq. 4.15), the shaft direction is fixed by the port, so the tip is

    p = w + L (p_port - w) / |p_port - w|,

and conversely the wrist that puts the tip on ``p`` is Eq. 4.14,
``w = p + L (p_port - p) / |p_port - p|``.

Frames follow :func:`echoguide.geometry.frame_from_axis`: the instrument
frame ("instr") has its origin at the tip and its z axis along the shaft
from the tip toward the handle; its roll about the shaft is set by the
wrist gimbal (``roll_rad``, measured in the robot frame). The wrist frame
("wrist") has the instrument's orientation and its origin at the wrist
connection, so ``instr_from_wrist`` is the constant translation ``(0, 0, L)``
that the thesis measures a priori.

The port geometry is the robot's calibration, measured once per set-up and
kept in a file (:mod:`echoguide.devices.port_calibration`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide import geometry

__all__ = ["PortKinematics", "wrist_target_mm"]


def wrist_target_mm(target_mm, port_mm, shaft_length_mm: float) -> np.ndarray:
    """Eq. 4.14: the wrist position that puts the tip of a shaft through the port on the target."""
    p = np.asarray(target_mm, dtype=float).reshape(3)
    port = np.asarray(port_mm, dtype=float).reshape(3)
    if not (math.isfinite(shaft_length_mm) and shaft_length_mm > 0):
        raise ValueError(f"shaft_length_mm must be positive, got {shaft_length_mm}")
    v = port - p
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise ValueError("target coincides with the port: the shaft direction is undefined")
    return p + shaft_length_mm * v / n


@dataclass(frozen=True)
class PortKinematics:
    """A shaft of ``shaft_length_mm`` held at the wrist, passing through ``port_mm`` (robot frame).

    Parameters
    ----------
    port_mm : (3,) array_like
        Port position in the robot base frame, mm.
    shaft_length_mm : float
        Tip-to-wrist length ``L`` (Eq. 4.14), mm.
    roll_rad : float
        Gimbal roll of the instrument about its shaft (robot frame convention
        of :func:`~echoguide.geometry.frame_from_axis`).
    """

    port_mm: np.ndarray
    shaft_length_mm: float
    roll_rad: float = 0.0

    def __post_init__(self) -> None:
        port = np.asarray(self.port_mm, dtype=float)
        if port.shape != (3,) or not np.all(np.isfinite(port)):
            raise ValueError(f"port_mm must be a finite 3-vector, got {self.port_mm!r}")
        if not (math.isfinite(self.shaft_length_mm) and self.shaft_length_mm > 0):
            raise ValueError(f"shaft_length_mm must be positive, got {self.shaft_length_mm}")
        if not math.isfinite(self.roll_rad):
            raise ValueError(f"roll_rad must be finite, got {self.roll_rad}")
        port.setflags(write=False)
        object.__setattr__(self, "port_mm", port)
        object.__setattr__(self, "shaft_length_mm", float(self.shaft_length_mm))
        object.__setattr__(self, "roll_rad", float(self.roll_rad))

    @property
    def instr_from_wrist(self) -> np.ndarray:
        """(4, 4) constant transform: the wrist sits ``L`` up the shaft from the tip."""
        m = np.eye(4)
        m[2, 3] = self.shaft_length_mm
        return m

    def wrist_for_tip(self, tip_mm) -> np.ndarray:
        """Eq. 4.14: wrist position (robot frame, mm) that puts the tip on ``tip_mm``."""
        return wrist_target_mm(tip_mm, self.port_mm, self.shaft_length_mm)

    def shaft_direction(self, wrist_mm) -> np.ndarray:
        """Unit shaft direction from the tip toward the handle (robot frame) for a wrist position."""
        w = np.asarray(wrist_mm, dtype=float).reshape(3)
        v = w - self.port_mm
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            raise ValueError("wrist coincides with the port: the shaft direction is undefined")
        return v / n

    def tip_for_wrist(self, wrist_mm) -> np.ndarray:
        """Tip position (robot frame, mm) for a wrist position (inverse of Eq. 4.14)."""
        w = np.asarray(wrist_mm, dtype=float).reshape(3)
        return w - self.shaft_length_mm * self.shaft_direction(w)

    def robot_from_instr(self, wrist_mm) -> np.ndarray:
        """(4, 4) instrument pose in the robot frame (tip origin, z toward the handle)."""
        return geometry.frame_from_axis(self.tip_for_wrist(wrist_mm), self.shaft_direction(wrist_mm), self.roll_rad)

    def robot_from_wrist(self, wrist_mm) -> np.ndarray:
        """(4, 4) wrist pose in the robot frame (Eq. 4.15's ``T_Wrist^Robot``)."""
        return self.robot_from_instr(wrist_mm) @ self.instr_from_wrist

    def wrist_from_robot(self, wrist_mm) -> np.ndarray:
        """(4, 4) inverse of :meth:`robot_from_wrist`, as used in Eq. 4.2."""
        return geometry.invert_transform(self.robot_from_wrist(wrist_mm))

