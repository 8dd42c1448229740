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


def _provoking_scene():
    """The shaft passes over the crossing perpendicular to string 1 (25 degrees out of the target's
    plane, tip 6 mm past the crossing), so shaft + string 1 make a perpendicular, intersecting pair."""
    c = np.array([0.0, 0.0, 48.0])
    s = 1 / math.sqrt(2)
    d2 = np.array([s, -s, 0.0])
    shaft = d2 * math.cos(math.radians(25.0)) + np.array([0.0, 0.0, -math.sin(math.radians(25.0))])
    place = InstrumentPlacement(c - 6.0 * shaft + np.array([0.0, 0.0, -0.8]), shaft)
    return ServoTankScene(place, target_center_mm=c, seed=3)


def _uses_shaft(pose, truth) -> bool:
    return min(_line_angle_deg(d, truth.instrument_direction) for d in (pose.direction1, pose.direction2)) < 12.0


def test_instrument_string_confusion_impossible_in_a_provoking_scene():
    scene = _provoking_scene()
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    found = 0
    for n in range(8):
        sim = scene.simulate(n / 25, n)
        pose = TargetTracker().detect(sim.volume, exclude=itrack.update(sim.volume))
        if not pose.found:
            continue
        found += 1
        assert not _uses_shaft(pose, sim.truth), n
        assert np.linalg.norm(pose.position_mm - sim.truth.target_position_mm) < 1.5
    assert found >= 3


def test_the_provoking_scene_does_provoke():
    """Without its instrument checks the pair search does take the shaft here (so the test above can fail)."""
    scene = _provoking_scene()
    used = 0
    for n in range(8):
        sim = scene.simulate(n / 25, n)
        tracker = TargetTracker()
        tracker._is_instrument = lambda *args, **kwargs: False  # disable every instrument check
        pose = tracker.detect(sim.volume)
        used += bool(pose.found and _uses_shaft(pose, sim.truth))
    assert used >= 1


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
