"""Tests for echoguide.volume.Volume: validation, derived geometry, immutability."""

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from echoguide import Volume

SPACING = np.array([0.547, 0.625, 0.392])


def oblique_affine(origin=(-12.5, 3.25, 7.0)):
    """Rotation (30 deg about (1, 2, 2)/3) times anisotropic spacing."""
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    a = np.radians(30.0)
    R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    A = np.eye(4)
    A[:3, :3] = R * SPACING
    A[:3, 3] = origin
    return A, R


def voxels(shape=(4, 5, 6), dtype=np.uint8):
    return np.arange(np.prod(shape)).reshape(shape).astype(dtype)


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_supported_dtypes(dtype):
    v = Volume(voxels(dtype=dtype), np.eye(4))
    assert v.voxels.dtype == dtype


def test_voxels_validation_errors():
    with pytest.raises(TypeError, match="voxels must be a numpy.ndarray, got list"):
        Volume([[[1]]], np.eye(4))
    with pytest.raises(ValueError, match=r"voxels must be 3-D .* got shape \(4, 5\)"):
        Volume(np.zeros((4, 5), np.uint8), np.eye(4))
    with pytest.raises(ValueError, match=r"voxels must not be empty, got shape \(0, 5, 6\)"):
        Volume(np.zeros((0, 5, 6), np.uint8), np.eye(4))
    with pytest.raises(ValueError,
                       match="dtype int32 is not supported; allowed dtypes are uint8, uint16, int16, float32"):
        Volume(np.zeros((2, 2, 2), np.int32), np.eye(4))
    with pytest.raises(ValueError, match="dtype float64 is not supported"):
        Volume(np.zeros((2, 2, 2)), np.eye(4))
    with pytest.raises(ValueError, match="native byte order"):
        Volume(np.zeros((2, 2, 2), np.dtype(np.uint16).newbyteorder("S")), np.eye(4))
    bad = np.zeros((2, 2, 2), np.float32)
    bad[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match="must all be finite"):
        Volume(bad, np.eye(4))
    bad[1, 0, 1] = np.inf
    with pytest.raises(ValueError, match="must all be finite"):
        Volume(bad, np.eye(4))


def test_affine_validation_errors():
    vox = voxels()
    with pytest.raises(ValueError, match=r"us_from_ijk must have shape \(4, 4\), got \(3, 3\)"):
        Volume(vox, np.eye(3))
    with pytest.raises(TypeError, match="us_from_ijk must be a 4x4 array of real numbers"):
        Volume(vox, "identity")
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="us_from_ijk must contain only finite values"):
        Volume(vox, nan)
    row = np.eye(4)
    row[3, 2] = 1e-3
    with pytest.raises(ValueError, match=r"us_from_ijk: last row must be \[0, 0, 0, 1\]"):
        Volume(vox, row)
    zero = np.diag([1.0, 0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="us_from_ijk: column 1 has zero length"):
        Volume(vox, zero)
    skew = np.eye(4)
    skew[:3, 2] = [0.1, 0.0, np.sqrt(0.99)]  # cos(angle between columns 0 and 2) = 0.1
    with pytest.raises(ValueError, match=r"us_from_ijk: columns 0 and 2 are not orthogonal \(cos = 0\.1\)"):
        Volume(vox, skew)
    left = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="left-handed"):
        Volume(vox, left)


def test_affine_orthogonality_tolerance_is_relative():
    A = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    A[0, 1] = 1e-3 * 1e-8  # cos ~ 1e-8: accepted
    Volume(voxels(), A)
    A[0, 1] = 1e-3 * 1e-4  # cos ~ 1e-4: rejected even though the entry is tiny
    with pytest.raises(ValueError, match="columns 0 and 1 are not orthogonal"):
        Volume(voxels(), A)


def test_timestamp_and_frame_index_validation():
    vox = voxels()
    with pytest.raises(ValueError, match="timestamp_s must be finite"):
        Volume(vox, np.eye(4), timestamp_s=np.nan)
    with pytest.raises(TypeError, match="timestamp_s must be a real number, got str"):
        Volume(vox, np.eye(4), timestamp_s="0")
    with pytest.raises(TypeError, match="timestamp_s must be a real number, got bool"):
        Volume(vox, np.eye(4), timestamp_s=True)
    with pytest.raises(ValueError, match="frame_index must be non-negative, got -1"):
        Volume(vox, np.eye(4), frame_index=-1)
    with pytest.raises(TypeError, match="frame_index must be an int, got float"):
        Volume(vox, np.eye(4), frame_index=1.0)
    with pytest.raises(TypeError, match="frame_index must be an int, got bool"):
        Volume(vox, np.eye(4), frame_index=True)
    v = Volume(vox, np.eye(4), timestamp_s=np.float32(0.5), frame_index=np.int64(3))
    assert type(v.timestamp_s) is float and v.timestamp_s == 0.5
    assert type(v.frame_index) is int and v.frame_index == 3


# --------------------------------------------------------------------------
# derived geometry
# --------------------------------------------------------------------------


def test_derived_properties_oblique():
    A, R = oblique_affine()
    v = Volume(voxels((4, 5, 6)), A, timestamp_s=1.25, frame_index=2)
    assert v.shape_xyz == (6, 5, 4)
    np.testing.assert_allclose(v.spacing_mm, SPACING, rtol=1e-15)
    np.testing.assert_array_equal(v.origin_mm, [-12.5, 3.25, 7.0])
    np.testing.assert_allclose(v.direction, R, atol=1e-15)
    np.testing.assert_allclose(v.direction.T @ v.direction, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(v.ijk_from_us @ v.us_from_ijk, np.eye(4), atol=1e-14)
    np.testing.assert_array_equal(v.ijk_from_us[3], [0, 0, 0, 1])
    np.testing.assert_allclose(v.extent_mm, SPACING * [6, 5, 4], rtol=1e-15)
    np.testing.assert_allclose(v.center_mm, A[:3, :3] @ [2.5, 2.0, 1.5] + A[:3, 3], atol=1e-14)


def test_point_conversion_round_trip_and_batch():
    A, _ = oblique_affine()
    v = Volume(voxels(), A)
    ijk = np.array([[0, 0, 0], [5, 4, 3], [2.5, 1.25, 0.5]], float)
    xyz = v.us_from_ijk_points(ijk)
    np.testing.assert_allclose(xyz[0], v.origin_mm, atol=1e-15)
    np.testing.assert_allclose(xyz[1], (A @ [5, 4, 3, 1])[:3], atol=1e-13)
    np.testing.assert_allclose(v.ijk_from_us_points(xyz), ijk, atol=1e-12)
    grid = np.zeros((2, 3, 4, 3))
    assert v.us_from_ijk_points(grid).shape == (2, 3, 4, 3)
    assert v.us_from_ijk_points([1, 2, 3]).shape == (3,)
    with pytest.raises(ValueError, match=r"ijk must have shape \(3,\) or \(\.\.\., 3\), got \(2, 2\)"):
        v.us_from_ijk_points(np.zeros((2, 2)))


def test_from_spacing_default_origin_centres_laterally_with_face_at_z0():
    nz, ny, nx = 204, 48, 128
    sx, sy, sz = 70.0 / nx, 30.0 / ny, 80.0 / nz
    v = Volume.from_spacing(np.zeros((nz, ny, nx), np.uint8), (sx, sy, sz), timestamp_s=2.0, frame_index=5)
    np.testing.assert_array_equal(v.spacing_mm, [sx, sy, sz])
    np.testing.assert_allclose(v.direction, np.eye(3))
    first = v.us_from_ijk_points([0, 0, 0])
    last = v.us_from_ijk_points([nx - 1, ny - 1, nz - 1])
    np.testing.assert_allclose(first[:2], -last[:2], atol=1e-12)  # voxel centres symmetric about x = y = 0
    assert first[2] == pytest.approx(sz / 2)  # near face of the first slice at z = 0
    np.testing.assert_allclose(v.center_mm, [0.0, 0.0, nz * sz / 2], atol=1e-12)
    np.testing.assert_allclose(v.extent_mm, [70.0, 30.0, 80.0])
    assert v.timestamp_s == 2.0 and v.frame_index == 5


def test_from_spacing_explicit_origin_and_errors():
    v = Volume.from_spacing(voxels(), [1, 2, 3], [10, 20, 30])
    np.testing.assert_array_equal(v.us_from_ijk, [[1, 0, 0, 10], [0, 2, 0, 20], [0, 0, 3, 30], [0, 0, 0, 1]])
    with pytest.raises(ValueError, match="spacing_mm must be finite and positive"):
        Volume.from_spacing(voxels(), [1, 0, 1])
    with pytest.raises(ValueError, match=r"spacing_mm must have shape \(3,\)"):
        Volume.from_spacing(voxels(), [1, 1])
    with pytest.raises(ValueError, match=r"origin_mm must have shape \(3,\)"):
        Volume.from_spacing(voxels(), [1, 1, 1], [0, 0])


# --------------------------------------------------------------------------
# immutability
# --------------------------------------------------------------------------


def test_read_only_views_and_caller_array_left_writable():
    arr = voxels()
    A, _ = oblique_affine()
    v = Volume(arr, A)
    assert np.shares_memory(v.voxels, arr)  # no copy for a C-contiguous input
    assert arr.flags.writeable
    arr[0, 0, 0] = 42  # caller may still write its own array
    with pytest.raises(ValueError, match="read-only"):
        v.voxels[0, 0, 0] = 1
    with pytest.raises(ValueError, match="read-only"):
        v.us_from_ijk[0, 0] = 2.0
    for prop in (v.spacing_mm, v.direction, v.ijk_from_us, v.extent_mm, v.center_mm, v.origin_mm):
        assert not prop.flags.writeable
    A[0, 3] = 999.0  # the affine was copied
    assert v.us_from_ijk[0, 3] == -12.5
    assert v.us_from_ijk.dtype == np.float64
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.timestamp_s = 1.0


def test_non_contiguous_input_is_copied_to_c_order():
    arr = np.asfortranarray(voxels((3, 4, 5)))
    v = Volume(arr, np.eye(4))
    assert v.voxels.flags.c_contiguous
    np.testing.assert_array_equal(v.voxels, arr)
    sliced = voxels((6, 4, 5))[::2]
    v2 = Volume(sliced, np.eye(4))
    assert v2.voxels.flags.c_contiguous and v2.voxels.shape == (3, 4, 5)


def test_with_voxels_keeps_geometry():
    A, _ = oblique_affine()
    v = Volume(voxels(), A, timestamp_s=1.0, frame_index=3)
    w = v.with_voxels(voxels(dtype=np.float32) * 0.5, timestamp_s=2.0)
    np.testing.assert_array_equal(w.us_from_ijk, v.us_from_ijk)
    assert w.voxels.dtype == np.float32
    assert (w.timestamp_s, w.frame_index) == (2.0, 3)
    u = v.with_voxels(voxels(), frame_index=4)
    assert (u.timestamp_s, u.frame_index) == (1.0, 4)
    with pytest.raises(ValueError, match=r"new_voxels must have shape \(4, 5, 6\)"):
        v.with_voxels(np.zeros((4, 5, 7), np.uint8))


def test_pickle_and_copy_keep_validation_and_read_only():
    A, _ = oblique_affine()
    v = Volume(voxels(), A, timestamp_s=0.25, frame_index=9)
    for clone in (pickle.loads(pickle.dumps(v)), copy.deepcopy(v)):
        np.testing.assert_array_equal(clone.voxels, v.voxels)
        assert np.array_equal(clone.us_from_ijk, v.us_from_ijk)
        assert (clone.timestamp_s, clone.frame_index) == (0.25, 9)
        assert not clone.voxels.flags.writeable and not clone.us_from_ijk.flags.writeable


def test_repr_is_compact():
    v = Volume.from_spacing(np.zeros((50, 40, 30), np.uint8), [0.5, 0.5, 0.5])
    text = repr(v)
    assert "shape_xyz=(30, 40, 50)" in text and "uint8" in text and len(text) < 200
