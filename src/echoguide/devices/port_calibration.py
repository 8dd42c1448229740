"""The robot's port calibration file: :class:`~echoguide.devices.port_kinematics.PortKinematics` as JSON.

The port geometry is measured once per set-up (port position and shaft
length from the robot's own encoders, e.g. by pivoting the shaft about the
port): :func:`save_port_calibration` writes it and
:func:`load_port_calibration` reads it back, checked field by field (the
file is input from outside: its size is bounded, every field validated). ::

    {"schema": "echoguide.port-calibration/1",
     "frame": "robot",
     "port_mm": [x, y, z],          # port position, robot base frame, mm
     "shaft_length_mm": L,          # tip to wrist connection, mm (> 0)
     "roll_rad": r}                 # gimbal roll about the shaft (optional, default 0)
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from echoguide.devices.port_kinematics import PortKinematics

__all__ = ["load_port_calibration", "save_port_calibration", "CALIBRATION_SCHEMA"]

CALIBRATION_SCHEMA = "echoguide.port-calibration/1"
"""The ``schema`` field of a port calibration file."""

_MAX_FILE_BYTES = 64 * 1024



def save_port_calibration(path, kinematics: PortKinematics) -> None:
    """Write ``kinematics`` as a port calibration file (JSON, see the module docstring)."""
    if not isinstance(kinematics, PortKinematics):
        raise TypeError(f"kinematics must be a PortKinematics, got {type(kinematics).__name__}")
    doc = {"schema": CALIBRATION_SCHEMA, "frame": "robot", "port_mm": [float(v) for v in kinematics.port_mm],
           "shaft_length_mm": kinematics.shaft_length_mm, "roll_rad": kinematics.roll_rad}
    tmp = f"{os.fspath(path)}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def load_port_calibration(path) -> PortKinematics:
    """Read a port calibration file (see the module docstring).

    Raises
    ------
    ValueError
        A file that is not such a calibration; the message names the field.
    OSError
        A file that cannot be read.
    """
    with open(path, "rb") as f:
        raw = f.read(_MAX_FILE_BYTES + 1)
    if len(raw) > _MAX_FILE_BYTES:
        raise ValueError(f"{os.fspath(path)}: over {_MAX_FILE_BYTES} bytes, not a port calibration")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{os.fspath(path)}: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{os.fspath(path)}: expected a JSON object")
    if doc.get("schema") != CALIBRATION_SCHEMA:
        raise ValueError(f"{os.fspath(path)}: field 'schema' must be {CALIBRATION_SCHEMA!r}, got {doc.get('schema')!r}")
    if doc.get("frame", "robot") != "robot":
        raise ValueError(f"{os.fspath(path)}: field 'frame' must be 'robot', got {doc.get('frame')!r}")

    def number(name, value):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{os.fspath(path)}: field {name!r} must be a finite number, got {value!r}")
        return float(value)

    port = doc.get("port_mm")
    if not isinstance(port, list) or len(port) != 3:
        raise ValueError(f"{os.fspath(path)}: field 'port_mm' must be a list of 3 numbers (mm), got {port!r}")
    port = [number("port_mm", v) for v in port]
    if "shaft_length_mm" not in doc:
        raise ValueError(f"{os.fspath(path)}: field 'shaft_length_mm' is missing")
    length = number("shaft_length_mm", doc["shaft_length_mm"])
    if length <= 0:
        raise ValueError(f"{os.fspath(path)}: field 'shaft_length_mm' must be positive, got {length}")
    roll = number("roll_rad", doc.get("roll_rad", 0.0))
    unknown = sorted(set(doc) - {"schema", "frame", "port_mm", "shaft_length_mm", "roll_rad"})
    if unknown:
        raise ValueError(f"{os.fspath(path)}: unknown field {unknown[0]!r}")
    return PortKinematics(np.array(port), length, roll)
