"""X-target tracker: known poses, no confusion with the instrument, tracking on the cam, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import Volume
from echoguide.sim import InstrumentPlacement, ServoTankScene, SimulatedSource
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetModel, TargetTracker


def _line_angle_deg(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


@pytest.mark.parametrize("centre", [(0.0, 0.0, 48.0), (-12.0, 3.0, 35.0), (10.0, -4.0, 60.0)])
def test_detect_recovers_known_target_poses(centre):
    """Tolerances: crossing within 0.6 mm, normal within 6 degrees, strings within 6 degrees."""
    far_away = InstrumentPlacement(np.array([0.0, 0.0, -300.0]), np.array([0.0, 0.0, -1.0]))  # out of view
    scene = ServoTankScene(far_away, target_center_mm=np.array(centre), seed=2)
    sim = scene.simulate(0.1)
    pose = TargetTracker().detect(sim.volume)
    truth = sim.truth
    assert pose.found
    assert np.linalg.norm(pose.position_mm - truth.target_position_mm) < 0.6
    assert _line_angle_deg(pose.normal, truth.target_normal) < 6.0
    for d in (pose.direction1, pose.direction2):
        assert min(_line_angle_deg(d, truth.target_direction1), _line_angle_deg(d, truth.target_direction2)) < 6.0
    R = pose.us_from_target[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0
    np.testing.assert_allclose(pose.us_from_target[:3, 3], pose.position_mm)
    n = np.cross(pose.direction1, pose.direction2)
    np.testing.assert_allclose(pose.normal, n / np.linalg.norm(n), atol=1e-9)  # unit d1 x d2


def test_instrument_string_confusion_impossible_in_a_provoking_scene():
    """The shaft lies in the target's plane, perpendicular to one string and crossing the other near the
    X, so shaft + string make a perpendicular, intersecting pair; the tip touches the target. The
    reported X must be the strings', never include the shaft."""
    c = np.array([0.0, 0.0, 48.0])
    s = 1 / math.sqrt(2)
    shaft = np.array([-s, s, 0.0])  # along string 2's perpendicular in the string plane: parallel to d1 flipped
    place = InstrumentPlacement(c + np.array([0.0, 0.0, -1.2]), shaft / np.linalg.norm(shaft))
    scene = ServoTankScene(place, target_center_mm=c, seed=3)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    ttrack = TargetTracker()
    for frame in SimulatedSource(scene, n_frames=6):
        ipose = itrack.update(frame.volume)
        pose = ttrack.update(frame.volume, exclude=ipose)
        if not pose.found:
            continue
        for d in (pose.direction1, pose.direction2):
            ang = _line_angle_deg(d, frame.truth.instrument_direction)
            v = pose.position_mm - frame.truth.instrument_tip_mm
            dist = np.linalg.norm(v - np.dot(v, frame.truth.instrument_direction) * frame.truth.instrument_direction)
            assert not (ang < 15.0 and dist < 3.0), "a string was taken along the instrument shaft"
        assert np.linalg.norm(pose.position_mm - frame.truth.target_position_mm) < 1.5


def test_tracks_the_target_on_the_cam_with_the_instrument_present():
    scene = ServoTankScene(bpm=60.0, seed=2)
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    ttrack = TargetTracker()
    errs = []
    for frame in SimulatedSource(scene, n_frames=30):
        pose = ttrack.update(frame.volume, exclude=itrack.update(frame.volume))
        if pose.found:
            errs.append(np.linalg.norm(pose.position_mm - frame.truth.target_position_mm))
    assert len(errs) >= 28
    assert math.sqrt(np.mean(np.square(errs))) < 0.5 and max(errs) < 1.5, errs


def test_no_target_in_an_empty_volume_and_bad_inputs():
    vol = Volume(np.zeros((60, 40, 60), np.uint8), np.eye(4))
    assert TargetTracker().detect(vol).status == "lost"
    with pytest.raises(TypeError, match="TargetModel"):
        TargetTracker("model")
    with pytest.raises(ValueError, match="backend"):
        TargetTracker(backend="gpu")
    with pytest.raises(TypeError, match="Volume"):
        TargetTracker().detect(np.zeros((5, 5, 5)))
    with pytest.raises(TypeError, match="exclude"):
        TargetTracker().detect(vol, exclude="instrument")
    with pytest.raises(ValueError, match="perpendicular_tol_deg"):
        TargetModel(perpendicular_tol_deg=60.0)
    with pytest.raises(ValueError, match="segment_length_mm"):
        TargetModel(segment_length_mm=20.0, string_length_mm=14.0)
