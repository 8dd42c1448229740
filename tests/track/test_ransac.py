"""Tests of the RANSAC peer baseline (echoguide.track.ransac) against analytic and simulated truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("skimage")

from echoguide import Volume  # noqa: E402
from echoguide.geometry import line_angle_rad  # noqa: E402
from echoguide.sim import Instrument, InstrumentPlacement, TankScene  # noqa: E402
from echoguide.track.ransac import RansacLine, ransac_line  # noqa: E402

SPACING = (0.5, 0.6, 0.4)
SHAPE_ZYX = (120, 40, 100)


def _point_line_distance(p, a, d):
    """Distance (mm) of point ``p`` from the line through ``a`` along unit ``d``."""
    v = np.asarray(p, float) - np.asarray(a, float)
    return float(np.linalg.norm(v - (v @ d) * d))


def _line_volume(point, direction, *, t_range, sigma_mm=0.35, peak=200.0, noise=25, seed=0):
    """uint8 volume: a Gaussian-profile bright segment on uniform noise in [0, noise]."""
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    vol0 = Volume.from_spacing(np.zeros(SHAPE_ZYX, np.uint8), SPACING)
    k, j, i = np.indices(SHAPE_ZYX)
    xyz = vol0.us_from_ijk_points(np.stack([i, j, k], axis=-1).astype(float))
    v = xyz - point
    t = v @ direction
    dist2 = np.sum((v - t[..., None] * direction) ** 2, axis=-1)
    inside = (t >= t_range[0]) & (t <= t_range[1])
    signal = peak * np.exp(-dist2 / (2 * sigma_mm**2)) * inside
    rng = np.random.default_rng(seed)
    vox = np.clip(signal + rng.integers(0, noise + 1, SHAPE_ZYX), 0, 255).astype(np.uint8)
    return vol0.with_voxels(vox)


@pytest.fixture(scope="module")
def interior_line():
    """A segment that lies fully inside the field (neither end at the boundary)."""
    point = np.array([1.5, -0.8, 24.0])
    direction = np.array([0.8, 0.25, -0.45])
    direction /= np.linalg.norm(direction)
    return point, direction, _line_volume(point, direction, t_range=(-12.0, 12.0))


def _assert_close_to_line(res, point, direction, *, angle_deg=1.0, dist_mm=0.5):
    assert math.degrees(line_angle_rad(res.direction, direction)) < angle_deg
    # The fitted line passes within dist_mm of the true one (both ways, along the segment).
    for t in (-10.0, 0.0, 10.0):
        assert _point_line_distance(point + t * direction, res.point_mm, res.direction) < dist_mm
    assert _point_line_distance(res.point_mm, point, direction) < dist_mm


@pytest.mark.parametrize("seed", range(5))
def test_synthetic_line_recovered_within_1_deg_and_half_mm(interior_line, seed):
    point, direction, vol = interior_line
    res = ransac_line(vol, seed=seed)
    assert isinstance(res, RansacLine)
    _assert_close_to_line(res, point, direction)
    assert np.isclose(np.linalg.norm(res.direction), 1.0)
    assert res.direction.shape == res.point_mm.shape == res.tip_mm.shape == (3,)
    assert 20 <= res.inlier_count <= res.n_points <= 4000
    assert res.elapsed_s > 0.0


def test_iterated_refit_recovers_a_band_as_wide_as_the_threshold():
    # sigma 0.5 mm: the bright voxels reach ~1 mm off the axis, close to the 1.5 mm
    # threshold, and a single refit on a tilted hypothesis' consensus set can be off by
    # more than 1 deg (observed up to 1.6 deg over seeds); re-selecting the inliers fixes it.
    point = np.array([1.5, -0.8, 24.0])
    direction = np.array([0.8, 0.25, -0.45]) / np.linalg.norm([0.8, 0.25, -0.45])
    vol = _line_volume(point, direction, t_range=(-12.0, 12.0), sigma_mm=0.5)
    for seed in range(5):
        _assert_close_to_line(ransac_line(vol, seed=seed, refit_iterations=3), point, direction)


def test_interior_segment_tip_is_the_deeper_end(interior_line):
    point, direction, vol = interior_line
    res = ransac_line(vol)
    # direction has -z, so the deeper end is point - 12 * direction.
    deep_end = point - 12.0 * direction
    assert np.linalg.norm(res.tip_mm - deep_end) < 1.5
    assert res.direction @ direction > 0.99  # tip -> other end


def test_segment_entering_from_the_boundary_tip_is_the_inner_end():
    # Enters from the deep face (z max) and ends inside, higher up: the tip is the
    # shallow end, although the other end is deeper.
    point = np.array([0.0, 0.0, 20.0])  # inner end (tip)
    direction = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])  # tip -> deep boundary
    vol = _line_volume(point, direction, t_range=(0.0, 100.0))
    res = ransac_line(vol)
    assert res is not None
    assert math.degrees(line_angle_rad(res.direction, direction)) < 1.0
    assert res.direction @ direction > 0.99
    assert np.linalg.norm(res.tip_mm - point) < 1.5


def test_tank_tape_steel_phi_0p5_direction_error():
    phi = 0.5
    truth_dir = np.array([-math.cos(phi), 0.0, -math.sin(phi)])
    pose = InstrumentPlacement(np.array([0.0, 0.0, 40.0]), truth_dir, 0.0)
    inst = Instrument(diameter_mm=5.2, material="tape_steel")
    sim = TankScene(inst, pose, seed=1).simulate(0.0)
    res = ransac_line(sim.volume)
    assert res is not None
    err_deg = math.degrees(line_angle_rad(res.direction, sim.truth.instrument_direction))
    assert math.isfinite(err_deg)
    # Observed ~0.3 deg here; the shaft, not the mat, wins at this angle and seed.
    assert err_deg < 5.0
    # The bright echo is the shaft's leading surface, one radius toward the probe:
    # the truth tip is within radius + inlier threshold of the fitted line.
    assert _point_line_distance(sim.truth.instrument_tip_mm, res.point_mm, res.direction) < 2.6 + 1.5
    assert res.direction @ sim.truth.instrument_direction > 0.0  # oriented tip -> handle
    assert np.linalg.norm(res.tip_mm - sim.truth.instrument_tip_mm) < 2.6 + 1.5  # observed ~2.5 mm
    assert res.timestamp_s == sim.volume.timestamp_s


def test_tank_without_instrument_locks_onto_the_mat():
    # A known weakness of the peer: with no instrument it still reports a line,
    # lying in the bright absorptive mat at the bottom of the tank (~72 mm deep).
    scene = TankScene(Instrument(diameter_mm=5.2, material="tape_steel"), lambda t_s: None, seed=1)
    sim = scene.simulate(0.0)
    res = ransac_line(sim.volume)
    assert res is not None
    assert abs(res.point_mm[2] - scene.mat_depth_mm) < 3.0
    assert abs(res.direction[2]) < 0.1


def test_collinear_outlier_beyond_the_tip_does_not_move_it(interior_line):
    point, direction, vol = interior_line
    # A bright blob on the line's extension, 14 mm beyond the deep end (a speckle, or
    # the tank's mat in line with the shaft): an inlier of the infinite line.
    deep_end = point - 12.0 * direction
    blob_ijk = np.rint(vol.ijk_from_us_points(point - 26.0 * direction)).astype(int)
    vox = np.array(vol.voxels)
    i, j, k = blob_ijk
    vox[k - 1:k + 2, j - 1:j + 2, i - 1:i + 2] = 255
    vol = vol.with_voxels(vox)
    res = ransac_line(vol)
    assert np.linalg.norm(res.tip_mm - deep_end) < 1.5
    naive = ransac_line(vol, max_gap_mm=None)  # plain inlier extremes
    assert np.linalg.norm(naive.tip_mm - deep_end) > 10.0


def test_seeded_runs_are_identical(interior_line):
    _, _, vol = interior_line
    a = ransac_line(vol, seed=7, max_points=500)
    b = ransac_line(vol, seed=7, max_points=500)
    assert a.n_points == b.n_points == 500
    assert a.inlier_count == b.inlier_count
    np.testing.assert_array_equal(a.point_mm, b.point_mm)
    np.testing.assert_array_equal(a.direction, b.direction)
    np.testing.assert_array_equal(a.tip_mm, b.tip_mm)


def test_results_are_read_only(interior_line):
    res = ransac_line(interior_line[2])
    with pytest.raises(ValueError):
        res.direction[0] = 0.0
    with pytest.raises(AttributeError):
        res.inlier_count = 3


def test_blank_volume_returns_none():
    vol = Volume.from_spacing(np.full((20, 10, 30), 17, np.uint8), SPACING)
    assert ransac_line(vol) is None


def test_too_few_inliers_returns_none(interior_line):
    assert ransac_line(interior_line[2], min_inliers=10**6) is None


def test_bad_inputs_raise(interior_line):
    vol = interior_line[2]
    with pytest.raises(TypeError, match="volume"):
        ransac_line(np.zeros((4, 4, 4), np.uint8))
    bad = [
        ("brightest_fraction", 0.0, ValueError), ("brightest_fraction", 1.5, ValueError),
        ("brightest_fraction", "a", TypeError),
        ("max_points", 1, ValueError), ("max_points", 2.5, TypeError),
        ("residual_threshold_mm", 0.0, ValueError), ("residual_threshold_mm", float("nan"), ValueError),
        ("max_trials", 0, ValueError), ("seed", -1, ValueError), ("seed", 1.0, TypeError),
        ("min_inliers", 1, ValueError), ("min_inliers", True, TypeError),
        ("refit_iterations", -1, ValueError), ("refit_iterations", None, TypeError),
        ("max_gap_mm", 0.0, ValueError), ("max_gap_mm", "5", TypeError),
    ]
    for name, value, exc in bad:
        with pytest.raises(exc, match=name):
            ransac_line(vol, **{name: value})
