"""Imaging geometry: FieldOfView, its persistence with a Volume, inference from the data, toward_probe."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from echoguide import geometry, io
from echoguide.sim import ProbeGeometry, SceneFrame, Simulator, TissuePrimitive
from echoguide.track.field import cross_section_frame, field_of_view, infer_field_of_view, toward_probe
from echoguide.volume import FieldOfView, Volume

SECTOR = FieldOfView("sector", (1.0, -2.0, -3.0), (25.0, 18.0))


# ----------------------------------------------------------------------------------------------
# FieldOfView itself
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["curved", "Linear", "", None])
def test_bad_kind_is_refused(kind):
    with pytest.raises(ValueError, match="kind"):
        FieldOfView(kind)


@pytest.mark.parametrize("angles", [(0.0, 10.0), (10.0, 90.0), (-5.0, 10.0), (10.0, 95.0), (10.0,), (10.0, 20.0, 30.0)])
def test_half_angles_outside_0_90_are_refused(angles):
    with pytest.raises(ValueError, match="half_angles_deg"):
        FieldOfView("sector", (0.0, 0.0, 0.0), angles)


def test_half_angles_with_a_linear_field_are_refused():
    with pytest.raises(ValueError, match="sector"):
        FieldOfView("linear", (0.0, 0.0, 0.0), (20.0, 10.0))


@pytest.mark.parametrize("apex", [(0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.0, math.nan, 0.0), (math.inf, 0.0, 0.0)])
def test_bad_apex_is_refused(apex):
    with pytest.raises(ValueError, match="apex_mm"):
        FieldOfView("sector", apex)


def test_values_are_normalised_to_float_tuples():
    fov = FieldOfView("sector", np.array([1, 2, 3]), [20, 10])
    assert fov.apex_mm == (1.0, 2.0, 3.0) and all(type(a) is float for a in fov.apex_mm)
    assert fov.half_angles_deg == (20.0, 10.0) and isinstance(fov.half_angles_deg, tuple)


@pytest.mark.parametrize("fov", [FieldOfView("linear"), FieldOfView("sector"), SECTOR,
                                 FieldOfView("sector", (0.0, 0.0, 5.0), None)],
                         ids=["linear", "sector-default", "sector-angles", "sector-no-angles"])
def test_to_dict_from_dict_round_trip(fov):
    d = fov.to_dict()
    assert d["kind"] == fov.kind
    if fov.kind == "linear":
        assert d == {"kind": "linear"}
    else:
        assert d["apex_mm"] == list(fov.apex_mm)
        assert d["half_angles_deg"] == (None if fov.half_angles_deg is None else list(fov.half_angles_deg))
    back = FieldOfView.from_dict(d)
    assert back == fov
    # and through JSON, as the NRRD header and the label sidecars store it
    import json
    assert FieldOfView.from_dict(json.loads(json.dumps(d))) == fov


@pytest.mark.parametrize("obj", [None, [], "linear", {}, {"kind": "curved"}, {"kind": "sector", "half_angles_deg": [95, 10]}])
def test_from_dict_refuses_malformed_objects(obj):
    with pytest.raises(ValueError):
        FieldOfView.from_dict(obj)


def test_from_dict_fills_the_sector_defaults():
    assert FieldOfView.from_dict({"kind": "sector"}) == FieldOfView("sector", (0.0, 0.0, 0.0), None)


def test_beam_directions_linear_is_plus_z_everywhere():
    pts = np.random.default_rng(0).normal(scale=20.0, size=(4, 5, 3))
    dirs = FieldOfView("linear").beam_directions(pts)
    assert dirs.shape == (4, 5, 3)
    np.testing.assert_array_equal(dirs, np.broadcast_to([0.0, 0.0, 1.0], (4, 5, 3)))
    np.testing.assert_array_equal(FieldOfView("linear").beam_directions([3.0, -4.0, 1.0]), [0.0, 0.0, 1.0])


def test_beam_directions_sector_are_unit_vectors_from_the_apex():
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=20.0, size=(50, 3)) + np.array([0.0, 0.0, 40.0])
    dirs = SECTOR.beam_directions(pts)
    apex = np.array(SECTOR.apex_mm)
    expected = (pts - apex) / np.linalg.norm(pts - apex, axis=1, keepdims=True)
    np.testing.assert_allclose(dirs, expected, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    # a hand-computed one: straight below the apex, and 45 degrees in x-z
    np.testing.assert_allclose(SECTOR.beam_directions(apex + [0.0, 0.0, 7.0]), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(SECTOR.beam_directions(apex + [5.0, 0.0, 5.0]), [math.sqrt(0.5), 0.0, math.sqrt(0.5)],
                               atol=1e-12)
    # at the apex itself the beam is taken along +z (no NaN)
    np.testing.assert_array_equal(SECTOR.beam_directions(apex), [0.0, 0.0, 1.0])


def test_beam_directions_refuse_points_that_are_not_3d():
    with pytest.raises(ValueError, match="points_mm"):
        SECTOR.beam_directions(np.zeros((4, 2)))


def test_contains_is_the_pyramid_from_the_apex():
    fov = FieldOfView("sector", (0.0, 0.0, 0.0), (25.0, 18.0))
    tx, ty = math.tan(math.radians(25.0)), math.tan(math.radians(18.0))
    z = 40.0
    pts = np.array([
        [0.0, 0.0, z],                       # on the axis
        [0.95 * tx * z, 0.0, z],             # just inside laterally
        [1.05 * tx * z, 0.0, z],             # just outside laterally
        [0.0, 0.95 * ty * z, z],             # just inside in elevation
        [0.0, -1.05 * ty * z, z],            # just outside in elevation
        [0.9 * tx * z, -0.9 * ty * z, z],    # inside, near a corner
        [0.0, 0.0, -z],                      # behind the apex (mirror pyramid)
        [0.0, 0.0, 0.0],                     # the apex itself (z - az = 0)
        [0.95 * ty * z, 0.0, z],             # an elevation-sized x offset is inside laterally (tx > ty)
        [0.0, 0.95 * tx * z, z],             # a lateral-sized y offset is outside in elevation
    ])
    expected = [True, True, False, True, False, True, False, False, True, False]
    got = fov.contains(pts)
    assert got.dtype == bool and got.shape == (len(pts),)
    assert got.tolist() == expected
    # a shifted apex shifts the pyramid
    shifted = FieldOfView("sector", (10.0, 0.0, 5.0), (25.0, 18.0))
    assert shifted.contains([10.0, 0.0, 30.0]) and not shifted.contains([0.0, 0.0, 6.0])


def test_contains_without_half_angles_is_the_whole_box():
    pts = np.array([[0.0, 0.0, -5.0], [100.0, -100.0, 1.0]])
    for fov in (FieldOfView("linear"), FieldOfView("sector")):
        got = fov.contains(pts)
        assert got.shape == (2,) and got.all()
    assert FieldOfView("linear").contains(np.zeros((3, 4, 3))).shape == (3, 4)


# ----------------------------------------------------------------------------------------------
# A Volume keeps its field of view
# ----------------------------------------------------------------------------------------------

def _volume(fov, seed=0, shape=(6, 5, 4)):
    vox = np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)
    return Volume.from_spacing(vox, (0.5, 0.6, 0.4), timestamp_s=1.25, frame_index=3, field_of_view=fov)


def test_volume_refuses_a_field_of_view_of_the_wrong_type():
    with pytest.raises(TypeError, match="field_of_view"):
        Volume.from_spacing(np.zeros((2, 2, 2), np.uint8), (1.0, 1.0, 1.0), field_of_view={"kind": "linear"})


@pytest.mark.parametrize("fov", [SECTOR, FieldOfView("linear"), None], ids=["sector", "linear", "none"])
def test_field_of_view_survives_pickle_and_with_voxels(fov):
    vol = _volume(fov)
    back = pickle.loads(pickle.dumps(vol))
    assert back.field_of_view == fov
    np.testing.assert_array_equal(back.voxels, vol.voxels)
    assert not back.voxels.flags.writeable
    new = vol.with_voxels(np.zeros_like(vol.voxels), frame_index=9)
    assert new.field_of_view == fov and new.frame_index == 9


@pytest.mark.parametrize("fov", [SECTOR, FieldOfView("linear"), FieldOfView("sector"), None],
                         ids=["sector", "linear", "sector-no-angles", "none"])
def test_field_of_view_survives_write_and_read_volume(tmp_path, fov):
    vol = _volume(fov)
    path = tmp_path / "v.nrrd"
    io.write_volume(path, vol)
    back = io.read_volume(path)
    if fov is None:
        assert back.field_of_view is None
    else:
        assert back.field_of_view == fov
    np.testing.assert_array_equal(back.voxels, vol.voxels)
    np.testing.assert_allclose(back.us_from_ijk, vol.us_from_ijk)


@pytest.mark.parametrize("fov", [SECTOR, FieldOfView("linear"), None], ids=["sector", "linear", "none"])
def test_field_of_view_survives_write_and_read_sequence(tmp_path, fov):
    vols = [_volume(fov, seed=s).with_voxels(_volume(fov, seed=s).voxels, timestamp_s=0.1 * s, frame_index=s)
            for s in range(3)]
    path = tmp_path / "r.seq.nrrd"
    io.write_sequence(path, vols)
    rec = io.read_sequence(path)
    assert len(rec) == 3
    for v_in, v_out in zip(vols, rec.volumes):
        if fov is None:
            assert v_out.field_of_view is None
        else:
            assert v_out.field_of_view == fov
        np.testing.assert_array_equal(v_out.voxels, v_in.voxels)


# ----------------------------------------------------------------------------------------------
# infer_field_of_view
# ----------------------------------------------------------------------------------------------

def test_speckle_filling_the_box_means_a_scan_converted_box_of_parallel_beams():
    rng = np.random.default_rng(2)
    vox = rng.integers(1, 256, (60, 40, 50), dtype=np.uint8)  # non-zero everywhere
    fov = infer_field_of_view(Volume.from_spacing(vox, (0.5, 0.5, 0.5)))
    assert fov.kind == "linear" and fov.half_angles_deg is None


def _pyramid_volume(lat_deg, ele_deg, seed=3):
    """Voxel centres x in [-30, 30], y in [-20, 20], z in [10, 49.5] mm; speckle only inside the pyramid."""
    sx = sy = sz = 0.5
    nx, ny, nz = 121, 81, 80
    x0, y0 = -30.0, -20.0
    x = x0 + sx * np.arange(nx)
    y = y0 + sy * np.arange(ny)
    z = 10.0 + sz * np.arange(nz)
    inside = ((np.abs(x)[None, None, :] <= math.tan(math.radians(lat_deg)) * z[:, None, None])
              & (np.abs(y)[None, :, None] <= math.tan(math.radians(ele_deg)) * z[:, None, None]))
    rng = np.random.default_rng(seed)
    vox = np.where(inside, rng.integers(1, 256, inside.shape), 0).astype(np.uint8)
    return Volume.from_spacing(vox, (sx, sy, sz), origin_mm=(x0, y0, 10.0)), inside


@pytest.mark.parametrize("lat,ele", [(25.0, 18.0), (12.0, 20.0)])
def test_a_pyramid_of_echoes_gives_its_half_angles(lat, ele):
    vol, inside = _pyramid_volume(lat, ele)
    assert 0.1 < inside.mean() < 0.9  # the pyramid neither fills nor misses the box
    fov = infer_field_of_view(vol)
    assert fov.kind == "sector" and fov.apex_mm == (0.0, 0.0, 0.0)
    assert fov.half_angles_deg is not None
    np.testing.assert_allclose(fov.half_angles_deg, (lat, ele), atol=1.5)
    # the inferred pyramid holds every echo
    k, j, i = np.nonzero(vol.voxels)
    assert fov.contains(vol.us_from_ijk_points(np.stack([i, j, k], axis=1).astype(float))).all()


def test_too_few_echoes_or_echoes_above_the_face_give_parallel_beams():
    vol, _ = _pyramid_volume(25.0, 18.0)
    assert infer_field_of_view(vol).half_angles_deg is not None
    empty = vol.with_voxels(np.zeros_like(vol.voxels))
    assert infer_field_of_view(empty) == FieldOfView("linear")
    # the same echoes in a box shifted 20 mm up, so that its shallowest echoes lie above the face (z <= 0):
    # not a sector from the us origin
    shifted = Volume.from_spacing(vol.voxels, vol.spacing_mm, origin_mm=(-30.0, -20.0, -10.0))
    assert infer_field_of_view(shifted) == FieldOfView("linear")


def test_field_of_view_prefers_the_volumes_own():
    vol, _ = _pyramid_volume(25.0, 18.0)
    assert field_of_view(vol).half_angles_deg is not None  # inferred
    own = Volume(vol.voxels, vol.us_from_ijk, field_of_view=FieldOfView("linear"))
    assert field_of_view(own) == FieldOfView("linear")


# ----------------------------------------------------------------------------------------------
# toward_probe
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d", [(-0.866, 0.0, -0.5), (0.3, -0.4, 0.866), (1.0, 0.0, 0.0), (0.2, 0.9, 0.1)])
def test_toward_probe_linear_is_the_roll_reference(d):
    d = np.asarray(d) / np.linalg.norm(d)
    e1, _ = geometry.roll_reference(d)
    pts = np.random.default_rng(4).normal(scale=15.0, size=(7, 3)) + [0.0, 0.0, 40.0]
    u = toward_probe(FieldOfView("linear"), pts, d)
    assert u.shape == (7, 3)
    np.testing.assert_allclose(u, np.broadcast_to(e1, (7, 3)), atol=1e-12)
    np.testing.assert_allclose(toward_probe(FieldOfView("linear"), pts[0], d), e1, atol=1e-12)


def test_toward_probe_sector_off_axis_points_back_to_the_apex():
    fov = FieldOfView("sector", (0.0, 0.0, 0.0), (30.0, 20.0))
    d = np.array([-0.8, 0.1, -0.59])
    d = d / np.linalg.norm(d)
    p = np.array([12.0, -5.0, 35.0])  # ~19 degrees off the axis laterally
    u = toward_probe(fov, p, d)
    assert abs(np.linalg.norm(u) - 1.0) < 1e-12
    assert abs(u @ d) < 1e-12
    to_apex = np.array(fov.apex_mm) - p
    assert u @ to_apex > 0
    # exactly the part of (apex - p) perpendicular to d
    perp = to_apex - (to_apex @ d) * d
    np.testing.assert_allclose(u, perp / np.linalg.norm(perp), atol=1e-12)
    # and not the linear answer: off axis the beam is tilted
    e1, _ = geometry.roll_reference(d)
    assert math.degrees(math.acos(np.clip(u @ e1, -1, 1))) > 5.0


def test_toward_probe_falls_back_when_the_beam_runs_along_the_shaft():
    fov = FieldOfView("sector")
    p = np.array([3.0, 4.0, 12.0])
    d = p / np.linalg.norm(p)  # shaft along the beam through p
    u = toward_probe(fov, p, d)
    assert np.all(np.isfinite(u)) and abs(np.linalg.norm(u) - 1.0) < 1e-9 and abs(u @ d) < 1e-9
    x = np.array([1.0, 0.0, 0.0]) - d[0] * d
    np.testing.assert_allclose(u, x / np.linalg.norm(x), atol=1e-9)


def test_cross_section_frame_is_right_handed_and_orthonormal():
    d = np.array([-0.7, 0.2, -0.68])
    d = d / np.linalg.norm(d)
    u, w = cross_section_frame(SECTOR, np.array([8.0, 3.0, 40.0]), d)
    m = np.stack([u, w, d], axis=1)
    np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) > 0.999


# ----------------------------------------------------------------------------------------------
# The simulator attaches its probe's field of view
# ----------------------------------------------------------------------------------------------

def test_probe_field_of_view():
    pyr = ProbeGeometry(pyramidal=True)
    assert pyr.field_of_view == FieldOfView("sector", (0.0, 0.0, 0.0), (pyr.half_angle_x_deg, pyr.half_angle_y_deg))
    assert pyr.field_of_view.half_angles_deg == (30.0, 15.0)
    custom = ProbeGeometry(pyramidal=True, half_angle_x_deg=22.0, half_angle_y_deg=11.0)
    assert custom.field_of_view.half_angles_deg == (22.0, 11.0)
    assert ProbeGeometry().field_of_view == FieldOfView("linear")
    # the fov mask the simulator blanks with is the field of view's pyramid
    small = ProbeGeometry(shape_xyz=(20, 10, 16), extent_mm=(40.0, 20.0, 30.0), pyramidal=True)
    x, y, z = small.axes_mm()
    pts = np.stack(np.meshgrid(z, y, x, indexing="ij")[::-1], axis=-1)
    np.testing.assert_array_equal(small.fov_mask(), small.field_of_view.contains(pts))


def test_simulated_volumes_carry_the_field_of_view_and_it_can_be_inferred():
    probe = ProbeGeometry(shape_xyz=(64, 32, 64), extent_mm=(70.0, 30.0, 60.0), pyramidal=True)
    tissue = TissuePrimitive("box", np.array([0.0, 0.0, 40.0]), (80.0, 40.0, 30.0), echogenicity=0.5, edge_mm=0.8)
    vol = Simulator(probe, seed=1).render(SceneFrame(tissue=(tissue,)))
    assert vol.field_of_view == probe.field_of_view
    inferred = infer_field_of_view(vol)
    assert inferred.half_angles_deg is not None
    np.testing.assert_allclose(inferred.half_angles_deg, (30.0, 15.0), atol=1.5)
    box = Simulator(ProbeGeometry(shape_xyz=(32, 16, 32), extent_mm=(70.0, 30.0, 60.0)), seed=1).render(SceneFrame())
    assert box.field_of_view == FieldOfView("linear")
