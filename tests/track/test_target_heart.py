"""X-target tracking in the beating heart: the X on the annuloplasty ring, the instrument present.

Scenarios of the live demo (25 volumes/s, the valve moving 10-15 mm per beat): the scene's drifting
instrument, and the instrument held with its tip 5 mm from the X on the atrial side, its shaft leaving
through the atrium at 45 degrees (as ``echoguide.sim.rigs.servo_heart_rig`` holds it). Ground truth
from the simulator; the instrument pose given to the target tracker is the instrument tracker's.

Tolerances (the demo's requirements): after the first detection the target is found in >= 95 % of
the volumes, the median position error is <= 0.5 mm, and no reported pose is more than 2 mm from the
truth (a robot would follow it). Measured when written: 98-100 % found, median 0.19-0.36 mm, max
0.51 mm; no pose at all in the volumes without an X.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide.sim import BeatingHeartScene, InstrumentPlacement
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker

RATE_HZ = 25.0


def _near_pose(scene: BeatingHeartScene):
    """Tip 5 mm beyond the X's crossing (atrial side, +z), shaft at 45 degrees away from the probe."""
    a = math.radians(45.0)
    d = np.array([math.sin(a), 0.0, math.cos(a)])

    def pose(t_s: float) -> InstrumentPlacement:
        c = scene.annulus_center_at(t_s) + np.array([-scene.target_radial_mm, 0.0, scene.target_atrial_mm])
        return InstrumentPlacement(c + np.array([0.0, 0.0, 5.0]), d, math.pi)

    return pose


def _heart(bpm: float, seed: int, pose: str, n: int, **kw) -> BeatingHeartScene:
    scene = BeatingHeartScene(bpm=bpm, seed=seed, duration_s=n / RATE_HZ + 1.0, **kw)
    if pose == "near":
        scene.instrument_pose = _near_pose(scene)
    return scene


def _run(scene: BeatingHeartScene, n: int, tracker: TargetTracker | None = None):
    """(found flags, position errors in mm of the found poses or None without a target, ms per update)."""
    itrack = InstrumentTracker(InstrumentModel.from_instrument(scene.instrument))
    ttrack = TargetTracker() if tracker is None else tracker
    found, errors = [], []
    for k in range(n):
        sim = scene.simulate(k / RATE_HZ, k)
        pose = ttrack.update(sim.volume, exclude=itrack.update(sim.volume))
        found.append(pose.found)
        if pose.found:
            truth = sim.truth.target_position_mm
            errors.append(math.inf if truth is None else float(np.linalg.norm(pose.position_mm - truth)))
    return np.array(found), np.array(errors)


@pytest.mark.slow
@pytest.mark.parametrize("bpm, seed, pose", [(60.0, 0, "default"), (120.0, 1, "near")])
def test_tracks_the_x_on_the_annuloplasty_ring_through_heart_beats(bpm, seed, pose):
    """100 consecutive volumes (4 s); found >= 95 % after the first detection, median <= 0.5 mm, max <= 2 mm."""
    n = 100
    found, errors = _run(_heart(bpm, seed, pose, n), n)
    assert found.any()
    first = int(np.argmax(found))
    assert first <= 10, first  # detected within 0.4 s, without any hint where to look
    after = found[first:]
    assert after.mean() >= 0.95, (after.mean(), "".join("t" if f else "." for f in found))
    assert np.median(errors) <= 0.5, np.median(errors)
    assert errors.max() <= 2.0, errors.max()


@pytest.mark.slow
def test_no_pose_without_an_x_in_the_beating_heart():
    """Myocardium, annulus, leaflets and the atrial wall make crossing ridges: none may be reported
    (the instrument tracker loses the instrument held by the ring in most of these volumes, so the
    target tracker cannot rely on its exclusion)."""
    scene = _heart(120.0, 3, "near", 40, with_target=False)
    found, _ = _run(scene, 40)
    assert not found.any(), "".join("X" if f else "." for f in found)


class _VanishingX(BeatingHeartScene):
    """The X is there for the first second, then gone (cut off, or out of the beam)."""

    def target_at(self, t_s: float):
        return None if t_s >= 1.0 else super().target_at(t_s)


@pytest.mark.slow
def test_no_false_pose_when_the_tracked_x_vanishes():
    """A tracker locked on the X must not move to tissue nearby when the X disappears: every pose after
    the X has gone is false (its error counts as infinite)."""
    n = 40
    scene = _VanishingX(bpm=60.0, seed=0, duration_s=n / RATE_HZ + 1.0)
    found, errors = _run(scene, n)
    before = found[:int(RATE_HZ)]
    assert before[2:].all(), "".join("t" if f else "." for f in found)
    assert not found[int(RATE_HZ):].any(), "".join("t" if f else "." for f in found)
    assert errors.max() <= 2.0


@pytest.mark.slow
def test_region_of_interest_restricts_detection():
    """Detection around a point given by the caller (a surgeon pointing at the fiducial): found when the X
    lies within the region, not found when the region is elsewhere; bad regions raise."""
    scene = _heart(60.0, 2, "default", 2)
    sim = scene.simulate(0.2, 5)
    truth = sim.truth.target_position_mm
    near = TargetTracker().detect(sim.volume, roi_center_mm=truth + np.array([3.0, -2.0, 4.0]), roi_radius_mm=10.0)
    assert near.found and np.linalg.norm(near.position_mm - truth) < 0.5
    away = TargetTracker().detect(sim.volume, roi_center_mm=truth + np.array([0.0, 0.0, -30.0]), roi_radius_mm=8.0)
    assert not away.found
    with pytest.raises(ValueError, match="roi_center_mm"):
        TargetTracker().detect(sim.volume, roi_center_mm=[1.0, 2.0])
    with pytest.raises(ValueError, match="roi_radius_mm"):
        TargetTracker().detect(sim.volume, roi_center_mm=truth, roi_radius_mm=-1.0)
    with pytest.raises(ValueError, match="roi_radius_mm needs roi_center_mm"):
        TargetTracker().update(sim.volume, roi_radius_mm=5.0)
