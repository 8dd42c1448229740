"""The robot's port calibration file: round trip, and every broken field refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.devices.port_calibration import load_port_calibration, save_port_calibration
from echoguide.devices.port_kinematics import PortKinematics



def test_port_calibration_round_trips_through_its_file(tmp_path):
    kin = PortKinematics(np.array([12.5, -3.25, 80.0]), 151.2, roll_rad=0.7)
    path = tmp_path / "port.json"
    save_port_calibration(path, kin)
    back = load_port_calibration(path)
    np.testing.assert_array_equal(back.port_mm, kin.port_mm)
    assert (back.shaft_length_mm, back.roll_rad) == (kin.shaft_length_mm, kin.roll_rad)
    # the same kinematics: the tip for a wrist position agrees exactly
    w = np.array([30.0, 10.0, 200.0])
    np.testing.assert_array_equal(back.tip_for_wrist(w), kin.tip_for_wrist(w))


@pytest.mark.parametrize("doc, field", [
    ({"port_mm": [0, 0, 0], "shaft_length_mm": 150}, "schema"),
    ({"schema": "echoguide.port-calibration/1", "shaft_length_mm": 150}, "port_mm"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0], "shaft_length_mm": 150}, "port_mm"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, "a", 0], "shaft_length_mm": 150}, "port_mm"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0, 0]}, "shaft_length_mm"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0, 0], "shaft_length_mm": -1}, "shaft_length_mm"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0, 0], "shaft_length_mm": 150, "roll_rad": True},
     "roll_rad"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0, 0], "shaft_length_mm": 150, "frame": "us"},
     "frame"),
    ({"schema": "echoguide.port-calibration/1", "port_mm": [0, 0, 0], "shaft_length_mm": 150, "length": 1},
     "length"),
])
def test_a_broken_port_calibration_is_refused_naming_the_field(tmp_path, doc, field):
    import json

    path = tmp_path / "port.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"'{field}'") as err:
        load_port_calibration(path)
    assert "\n" not in str(err.value)


def test_a_port_calibration_that_is_not_json_or_too_large_is_refused(tmp_path):
    path = tmp_path / "port.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        load_port_calibration(path)
    path.write_text(" " * 70_000)
    with pytest.raises(ValueError, match="not a port calibration"):
        load_port_calibration(path)
