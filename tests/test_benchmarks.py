"""The like-for-like machinery of the benchmarks: paired timings, the tracking window's box and crop, bench/ configs."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from echoguide.benchmarks import _crop_to_box, _paired_ms
from echoguide.track.instrument import SearchWindow
from echoguide.volume import Volume

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_paired_timings_are_medians_over_the_same_volumes():
    out = _paired_ms([1.0, 3.0, 2.0], [10.0, 30.0, 20.0])
    assert out == {"echoguide_ms_median": 2.0, "echoguide_n_volumes": 3, "baseline_ms_median": 20.0,
                   "baseline_n_volumes": 3, "speedup": 10.0}
    assert _paired_ms([100.0], [1.0])["speedup"] == 0.01  # a baseline faster than echoguide stays > 0


def test_paired_timings_refuse_different_volume_counts_and_report_none_when_empty():
    with pytest.raises(ValueError, match="not like for like"):
        _paired_ms([1.0, 2.0], [1.0])
    empty = _paired_ms([], [])
    assert empty["echoguide_n_volumes"] == empty["baseline_n_volumes"] == 0
    assert empty["echoguide_ms_median"] is None and empty["speedup"] is None


def _oblique_volume() -> Volume:
    rng = np.random.default_rng(0)
    vox = rng.integers(0, 255, size=(30, 20, 25), dtype=np.uint8)  # (nz, ny, nx)
    c, s = np.cos(0.3), np.sin(0.3)
    affine = np.array([[0.5 * c, -0.4 * s, 0.0, 3.0], [0.5 * s, 0.4 * c, 0.0, -2.0], [0.0, 0.0, 0.6, 10.0],
                       [0.0, 0.0, 0.0, 1.0]])
    return Volume(vox, affine, timestamp_s=1.5, frame_index=7)


def test_crop_keeps_every_voxel_at_its_us_position_and_covers_the_box():
    vol = _oblique_volume()
    lo, hi = vol.center_mm - 1.5, vol.center_mm + 1.5  # inside the grid
    crop = _crop_to_box(vol, lo, hi)
    assert crop.timestamp_s == 1.5 and crop.frame_index == 7
    nz, ny, nx = crop.voxels.shape
    assert nz < 30 and ny < 20 and nx < 25  # a part of the volume
    # each crop voxel is the original voxel at the same us position
    ijk_crop = np.array([[0, 0, 0], [nx - 1, ny - 1, nz - 1], [1, 2, 3]], dtype=float)
    ijk_orig = np.rint(vol.ijk_from_us_points(crop.us_from_ijk_points(ijk_crop))).astype(int)
    for (i, j, k), (i0, j0, k0) in zip(ijk_crop.astype(int), ijk_orig):
        assert crop.voxels[k, j, i] == vol.voxels[k0, j0, i0]
    # the box's corners fall inside the crop's index box
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    ijk = crop.ijk_from_us_points(corners)
    assert np.all(ijk >= -1e-9) and np.all(ijk <= np.array([nx - 1, ny - 1, nz - 1]) + 1e-9)


def test_crop_of_a_box_outside_the_grid_is_clipped_to_at_least_two_voxels():
    vol = _oblique_volume()
    crop = _crop_to_box(vol, [500.0, 500.0, 500.0], [600.0, 600.0, 600.0])
    assert min(crop.voxels.shape) >= 2


def test_search_window_box_is_the_segment_ends_plus_the_margin():
    w = SearchWindow(np.array([1.0, 2.0, 40.0]), np.array([0.6, 0.0, -0.8]), 30.0, 5.0)
    lo, hi = w.box_mm()
    np.testing.assert_allclose(lo, [1.0 - 9.0 - 5.0, 2.0 - 5.0, 40.0 - 12.0 - 5.0])
    np.testing.assert_allclose(hi, [1.0 + 9.0 + 5.0, 2.0 + 5.0, 40.0 + 12.0 + 5.0])


def test_track_step_says_what_its_baseline_ran():
    track_step = _load_script("track_step")
    args = argparse.Namespace(ref="HEAD~1", volumes=Path("/tmp/w.npz"), repeats=5, rounds=2, load=1)
    cfg = track_step.baseline_config(args, 80, list(range(70)))
    assert "HEAD~1" in cfg["implementation"] and cfg["n_volumes"] == 80 and cfg["steady_state_volumes"] == 70
    assert cfg["repetitions_per_volume"] == 10 and cfg["load_processes"] == 1 and "numba" in cfg["threads"]
    none = track_step.baseline_config(argparse.Namespace(ref=None), 80, [])
    assert none["implementation"] is None and none["measured_in_this_run"] is False
    json.dumps(cfg)


def test_tracker_wakeup_says_what_its_baseline_ran():
    wakeup = _load_script("tracker_wakeup")
    args = argparse.Namespace(volumes=150, rounds=3, work_ms=5.0, no_load=False)
    cfg = wakeup.baseline_config(args, 2)
    assert "pin=False" in cfg["implementation"] and "pin=True" in cfg["compared_with"]
    assert cfg["n_volumes"] == {"per_run": 150, "timed_per_run": 140, "timed_total": 420}
    assert cfg["repetitions"]["rounds"] == 3 and cfg["threads"] == {"cpus": 2} and cfg["load"]
    json.dumps(cfg)


def test_physics_echo_line_finds_a_straight_echo_parallel_to_its_axis_and_a_tilted_one_tilted():
    """bench/physics_echo_line.py's centroid line on a synthetic rim echo: a blurred line one radius above a
    known axis (toward the probe). Parallel to the axis it converges within 0.2 deg of it; an echo tilted by
    3 deg from the axis is reported 3 deg off (within 0.3 deg)."""
    echo = _load_script("physics_echo_line")
    sp = 0.4
    z, y, x = np.meshgrid(np.arange(100) * sp + 10.0, np.arange(40) * sp - 8.0, np.arange(120) * sp - 24.0,
                          indexing="ij")
    A = np.diag([sp, sp, sp, 1.0])
    A[:3, 3] = (-24.0, -8.0, 10.0)
    tip = np.array([-15.0, 0.0, 34.0])
    phi = np.radians(20.0)
    d = np.array([np.cos(phi), 0.0, -np.sin(phi)])
    e1 = np.array([-np.sin(phi), 0.0, -np.cos(phi)])  # perpendicular to d, toward the probe
    for tilt_deg in (0.0, 3.0):
        t = np.radians(tilt_deg)
        de = np.cos(t) * d + np.sin(t) * e1  # the echo's own direction
        start = tip + 2.5 * e1
        rel = np.stack([x, y, z], axis=-1) - start
        along = rel @ de
        dist = np.linalg.norm(rel - along[..., None] * de, axis=-1)
        amp_db = -40.0 * (dist / 1.2) ** 2  # a Gaussian echo across the line, in dB
        vox = np.where(along > 0, np.clip(255 * (1 + amp_db / 50.0), 0, 255), 0).astype(np.uint8)
        dirs = echo.centroid_line(vox, A, tip, d, 2.5, 3.0, 6)
        assert dirs, tilt_deg
        assert abs(echo._angle_deg(dirs[-1], d) - tilt_deg) <= (0.2 if tilt_deg == 0 else 0.3), tilt_deg
