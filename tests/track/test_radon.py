"""Radon transform kernels: agreement with the numpy reference and an analytic line integral."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide import Volume
from echoguide.track import _radon_kernels as K
from echoguide.track import radon
from echoguide.track.radon import RadonSampler, line_integral


@pytest.fixture(scope="module")
def random_volume():
    rng = np.random.default_rng(0)
    vox = rng.integers(0, 256, size=(20, 12, 16), dtype=np.uint8)
    aff = np.array([[0.5, 0, 0, -4.0], [0, 0.6, 0, -3.0], [0, 0, 0.4, 0.2], [0, 0, 0, 1]])
    return Volume(vox, aff)


def test_sample_kernel_agrees_with_numpy(random_volume):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-2, 22, size=(500, 3))  # includes points outside the volume
    np.testing.assert_allclose(K.sample_points(random_volume.voxels, pts),
                               radon.sample_numpy(random_volume.voxels, pts), rtol=1e-6, atol=1e-9)


def test_segment_kernels_agree_with_numpy(random_volume):
    rng = np.random.default_rng(2)
    origins = rng.uniform(0, 15, size=(40, 3))
    steps = rng.normal(size=(40, 3)) * 0.4
    np.testing.assert_allclose(K.segment_means(random_volume.voxels, origins, steps, 17),
                               radon.segment_means_numpy(random_volume.voxels, origins, steps, 17), rtol=1e-6)
    centers = rng.uniform(0, 15, size=(9, 3))
    np.testing.assert_allclose(K.segment_means_grid(random_volume.voxels, centers, steps[:7], 11),
                               radon.segment_means_grid_numpy(random_volume.voxels, centers, steps[:7], 11),
                               rtol=1e-6)


def test_pool_kernel_agrees_with_numpy(random_volume):
    nz, ny, nx = random_volume.voxels.shape
    out = np.empty(((nz + 1) // 2, (ny + 1) // 2, (nx + 1) // 2), dtype=np.float32)
    K.pool_smooth(random_volume.voxels, out)
    np.testing.assert_allclose(out, radon.pool_smooth_numpy(random_volume.voxels), rtol=1e-5)
    odd = np.ascontiguousarray(random_volume.voxels[:19, :11, :15])
    out = np.empty((10, 6, 8), dtype=np.float32)
    K.pool_smooth(odd, out)
    np.testing.assert_allclose(out, radon.pool_smooth_numpy(odd), rtol=1e-5)


def test_sampler_backends_agree_in_mm(random_volume):
    rng = np.random.default_rng(3)
    c = rng.uniform(-2, 2, size=(30, 3)) + np.array([0, 0, 4.0])
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = RadonSampler(random_volume, backend="numba").segment_means(c, d, 5.0, 0.3)
    b = RadonSampler(random_volume, backend="numpy").segment_means(c, d, 5.0, 0.3)
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_sample_offsets_agrees_with_sampling_the_points(random_volume):
    """Bases x offsets, in mm, partly outside the volume: the fused kernel against the numpy reference
    on the built points (which the numpy backend's sample_offsets itself uses)."""
    rng = np.random.default_rng(4)
    base = rng.uniform(-3, 3, size=(13, 3)) + np.array([0, 0, 4.0])
    off = rng.normal(size=(29, 3)) * 2.5
    pts = (base[:, None] + off[None]).reshape(-1, 3)
    want = RadonSampler(random_volume, backend="numpy").sample(pts).reshape(13, 29)
    got = RadonSampler(random_volume, backend="numba").sample_offsets(base, off)
    assert got.shape == (13, 29) and (want == 0).any() and (want > 0).mean() > 0.5  # inside and out
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(RadonSampler(random_volume, backend="numpy").sample_offsets(base, off), want)
    one = RadonSampler(random_volume).sample_offsets(base[0], off[:1])  # a single base and offset
    np.testing.assert_allclose(one, want[:1, :1], rtol=1e-9, atol=1e-9)


def test_line_integral_of_a_linear_ramp_is_analytic():
    """I(x, y, z) = 2 + 3 z (mm) sampled on a grid: trilinear interpolation is exact for it,
    and the integral over a segment is L * I(centre) whatever its direction."""
    spacing = np.array([0.5, 0.5, 0.25])
    nz, ny, nx = 200, 60, 60
    z = spacing[2] * np.arange(nz)
    vox = np.broadcast_to((2.0 + 3.0 * z)[:, None, None], (nz, ny, nx)).astype(np.float32)
    vol = Volume.from_spacing(np.ascontiguousarray(vox), spacing, origin_mm=np.zeros(3))
    centre = np.array([15.0, 15.0, 25.0])
    for d in ([1, 0, 0], [0, 0, 1], [1, 1, 1], [0.3, -0.2, 0.9]):
        d = np.asarray(d, dtype=float) / np.linalg.norm(d)
        expected = 20.0 * (2.0 + 3.0 * 25.0)
        assert line_integral(vol, centre, d, 20.0) == pytest.approx(expected, rel=1e-4)


def test_line_integral_along_a_bright_voxel_line():
    vox = np.zeros((30, 30, 30), dtype=np.uint8)
    vox[15, 15, :] = 200  # line along x through (j, k) = (15, 15)
    vol = Volume.from_spacing(vox, (1.0, 1.0, 1.0), origin_mm=np.zeros(3))
    on = line_integral(vol, [15.0, 15.0, 15.0], [1, 0, 0], 10.0)
    assert on == pytest.approx(2000.0, rel=1e-6)
    half = line_integral(vol, [15.0, 15.5, 15.0], [1, 0, 0], 10.0)  # half a voxel away: trilinear halves it
    assert half == pytest.approx(1000.0, rel=1e-6)
    assert line_integral(vol, [15.0, 15.0, 15.0], [0, 1, 0], 10.0) < 0.1 * on


def test_bad_inputs():
    with pytest.raises(TypeError, match="Volume"):
        RadonSampler(np.zeros((4, 4, 4)))
    vol = Volume(np.zeros((4, 4, 4), np.uint8), np.eye(4))
    with pytest.raises(ValueError, match="backend"):
        RadonSampler(vol, backend="gpu")
    with pytest.raises(ValueError, match="direction"):
        line_integral(vol, [0, 0, 0], [0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="length_mm"):
        line_integral(vol, [0, 0, 0], [1, 0, 0], -1.0)
