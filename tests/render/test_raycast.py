"""Ray caster: compositing closed forms (Eqs. 2.1-2.2), numba vs numpy, early termination, skipping, errors."""

import numpy as np
import pytest

from echoguide import Volume
from echoguide.render import Camera, classify, project, rays, render, ultrasound_transfer
from echoguide.render import _raycast_kernels as K


def _slab_volume(values_along_z, n_xy=5):
    """Isotropic 1 mm volume, (nz, n_xy, n_xy), slice k filled with values_along_z[k] (uint8)."""
    vals = np.asarray(values_along_z, dtype=np.uint8)
    vox = np.broadcast_to(vals[:, None, None], (len(vals), n_xy, n_xy)).copy()
    return Volume.from_spacing(vox, (1.0, 1.0, 1.0), origin_mm=(-(n_xy - 1) / 2, -(n_xy - 1) / 2, 0.0))


def _axial_camera(volume, size=5, fov=0.5):
    """Narrow camera looking straight down +z through the volume centre; the centre pixel's ray is the z axis."""
    c = np.asarray(volume.center_mm)
    return Camera(tuple(c - [0, 0, 1000.0]), tuple(c), up=(0, -1, 0), fov_y_deg=fov, width=size, height=size)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("step", [1.0, 0.5])
def test_uniform_slab_closed_form(backend, step):
    nz, value = 21, 40
    vol = _slab_volume([value] * nz)
    r = render(vol, _axial_camera(vol), step_voxels=step, backend=backend)
    n = int(round((nz - 1) / step)) + 1  # samples from k=0 to k=nz-1 inclusive
    expected = 1.0 - (1.0 - value / 255.0) ** n
    assert r.opacity[2, 2] == pytest.approx(expected, abs=1e-5)
    assert r.image[2, 2] == pytest.approx(expected, abs=1e-5)  # Eqs. 2.1-2.2 imply i == o
    np.testing.assert_allclose(r.image, r.opacity, atol=1e-6)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_two_layers_closed_form(backend):
    n1, n2, a, b = 7, 12, 30, 90
    vol = _slab_volume([a] * n1 + [b] * n2)
    r = render(vol, _axial_camera(vol), backend=backend)
    fa, fb = a / 255.0, b / 255.0
    # front layer: o1 = 1 - (1-a)^n1; the back layer adds (1 - o1)(1 - (1-b)^n2); i follows the same recursion
    o1 = 1.0 - (1.0 - fa) ** n1
    expected_i = o1 + (1.0 - fa) ** n1 * (1.0 - (1.0 - fb) ** n2)
    expected_o = 1.0 - (1.0 - fa) ** n1 * (1.0 - fb) ** n2
    assert expected_i == pytest.approx(expected_o)
    assert r.image[2, 2] == pytest.approx(expected_i, abs=1e-5)
    assert r.opacity[2, 2] == pytest.approx(expected_o, abs=1e-5)


def test_first_hit_depth_closed_form():
    # opacity after m samples of value v: 1 - (1-v)^m; first exceeds 0.5 at m* = ceil(log 0.5 / log(1-v) + tiny)
    value, nz = 60, 30
    vol = _slab_volume([value] * nz)
    cam = _axial_camera(vol)
    r = render(vol, cam)
    f = value / 255.0
    m = next(m for m in range(1, nz + 1) if 1 - (1 - f) ** m > 0.5)
    entry = 1000.0 - float(vol.center_mm[2])  # distance from the eye to the k=0 slice centre
    assert r.first_hit_depth_mm[2, 2] == pytest.approx(entry + (m - 1) * 1.0, abs=1e-3)


def test_rays_that_miss_give_zero():
    vol = _slab_volume([200] * 9)
    c = np.asarray(vol.center_mm)
    cam = Camera(tuple(c + [0, 0, -50.0]), tuple(c), up=(0, -1, 0), fov_y_deg=60.0, width=24, height=24)
    r = render(vol, cam)
    assert r.image[0, 0] == 0.0 and r.opacity[0, 0] == 0.0 and np.isinf(r.first_hit_depth_mm[0, 0])
    assert r.image[12, 12] > 0.9
    # a camera looking away from the volume sees nothing
    away = Camera(tuple(c + [0, 0, -50.0]), tuple(c + [0, 0, -100.0]), up=(0, -1, 0), width=8, height=8)
    r2 = render(vol, away)
    assert np.all(r2.image == 0.0) and np.all(np.isinf(r2.first_hit_depth_mm))


def test_oblique_affine_matches_axis_aligned():
    """The same data in a rotated frame, seen by the same rotated camera, gives the same picture."""
    rng = np.random.default_rng(0)
    vox = rng.integers(0, 60, size=(20, 16, 18), dtype=np.uint8)
    base = Volume.from_spacing(vox, (0.7, 0.9, 0.5), origin_mm=(-5.0, -6.0, 2.0))
    ang = np.deg2rad(30)
    R = np.eye(4)
    R[:3, :3] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
    R[:3, 3] = [3.0, -2.0, 1.0]
    rot = Volume(vox, R @ base.us_from_ijk)
    cam = Camera.for_volume(base, width=24, height=20)
    cam_rot = Camera(tuple((R @ [*cam.eye_mm, 1])[:3]), tuple((R @ [*cam.look_at_mm, 1])[:3]),
                     tuple(R[:3, :3] @ cam.up), cam.fov_y_deg, cam.width, cam.height)
    a, b = render(base, cam), render(rot, cam_rot)
    assert a.image.max() > 0.3
    np.testing.assert_allclose(a.image, b.image, atol=1e-5)


@pytest.fixture(scope="module")
def heart():
    from echoguide.sim import BeatingHeartScene

    return BeatingHeartScene(seed=1).simulate(0.2)


def test_numba_matches_numpy_reference(heart):
    vol = heart.volume
    cam = Camera.for_volume(vol, width=40, height=30)
    tf = ultrasound_transfer()
    a = render(vol, cam, transfer=tf, backend="numba")
    b = render(vol, cam, transfer=tf, backend="numpy")
    assert a.image.max() > 0.2
    assert np.max(np.abs(a.image - b.image)) < 1e-5
    assert np.max(np.abs(a.opacity - b.opacity)) < 1e-5
    fin = np.isfinite(b.first_hit_depth_mm)
    assert np.array_equal(fin, np.isfinite(a.first_hit_depth_mm))
    assert np.max(np.abs(a.first_hit_depth_mm[fin] - b.first_hit_depth_mm[fin]), initial=0.0) < 1e-3
    c = render(vol, cam, backend="numba", step_voxels=1.7, window=(40, 200))
    d = render(vol, cam, backend="numpy", step_voxels=1.7, window=(40, 200))
    assert np.max(np.abs(c.image - d.image)) < 1e-5


def test_brick_max_matches_reference(heart):
    vol = classify(heart.volume, transfer=ultrasound_transfer())
    np.testing.assert_array_equal(K.brick_max(vol, K.BRICK), K.brick_max_reference(vol, K.BRICK))


@pytest.mark.parametrize("transfer", [None, "us"])
def test_early_termination_and_empty_skip_within_one_grey_level(heart, transfer):
    vol = heart.volume
    tf = ultrasound_transfer() if transfer == "us" else None
    cam = Camera.for_volume(vol, width=48, height=40)
    full = render(vol, cam, transfer=tf)
    for kw in ({"early_termination": True}, {"empty_skip": True}, {"early_termination": True, "empty_skip": True}):
        fast = render(vol, cam, transfer=tf, **kw)
        assert np.max(np.abs(fast.image - full.image)) <= 1 / 255
        assert np.max(np.abs(fast.opacity - full.opacity)) <= 1 / 255
    skip = render(vol, cam, transfer=tf, empty_skip=True)
    assert np.max(np.abs(skip.image - full.image)) < 1e-6  # exact up to rounding


def test_empty_skip_exact_on_sparse_volume():
    rng = np.random.default_rng(3)
    vox = np.zeros((40, 36, 44), dtype=np.uint8)
    for _ in range(12):
        k, j, i = rng.integers(0, 36, 3)
        vox[k:k + 3, j:j + 2, i:i + 4] = rng.integers(50, 255)
    vox[-1, -1, -1] = 255  # a corner voxel: the edge bricks
    vol = Volume.from_spacing(vox, (0.5, 0.6, 0.4))
    for az in (0, 70, 200):
        cam = Camera.for_volume(vol, azimuth_deg=az, elevation_deg=35, width=48, height=48)
        a, b = render(vol, cam), render(vol, cam, empty_skip=True)
        assert a.image.max() > 0.1
        np.testing.assert_allclose(a.image, b.image, atol=1e-6)


def test_project_lands_on_the_voxel_the_ray_caster_sees():
    vox = np.zeros((32, 30, 34), dtype=np.uint8)
    ijk = (21, 9, 12)  # (i, j, k)
    vox[ijk[2], ijk[1], ijk[0]] = 255
    vol = Volume.from_spacing(vox, (0.8, 0.7, 0.5), origin_mm=(-12.0, -10.0, 1.0))
    blob_mm = vol.us_from_ijk_points(np.array(ijk, dtype=float))
    for az, el in ((25, 20), (-60, 10), (140, -30)):
        cam = Camera.for_volume(vol, azimuth_deg=az, elevation_deg=el, width=48, height=48)
        r = render(vol, cam, step_voxels=0.25)
        row, col = np.unravel_index(np.argmax(r.image), r.image.shape)
        pix, depth = project(cam, blob_mm)
        assert abs(pix[0, 0] - col) <= 1.0 and abs(pix[0, 1] - row) <= 1.0
        assert depth[0] == pytest.approx(np.linalg.norm(blob_mm - np.asarray(cam.eye_mm)))


def test_camera_rays_and_projection_round_trip():
    cam = Camera((10.0, -80.0, 20.0), (0.0, 0.0, 40.0), fov_y_deg=40.0, width=7, height=5)
    o, d = rays(cam)
    assert o.shape == d.shape == (5, 7, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    pts = o + 33.0 * d
    pix, depth = project(cam, pts.reshape(-1, 3))
    rows, cols = np.mgrid[0:5, 0:7]
    np.testing.assert_allclose(pix[:, 0], cols.ravel(), atol=1e-9)
    np.testing.assert_allclose(pix[:, 1], rows.ravel(), atol=1e-9)
    np.testing.assert_allclose(depth, 33.0)
    assert np.all(np.isnan(project(cam, np.asarray(cam.eye_mm) - cam.forward)[0]))


def test_default_view_probe_face_up_whole_volume_in_view(heart):
    vol = heart.volume
    cam = Camera.for_volume(vol)
    nx, ny, nz = vol.shape_xyz
    corners = vol.us_from_ijk_points(np.array([[i, j, k] for i in (0, nx - 1) for j in (0, ny - 1)
                                               for k in (0, nz - 1)], float))
    pix, _ = project(cam, corners)
    assert np.all((pix[:, 0] >= 0) & (pix[:, 0] <= cam.width - 1) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height - 1))
    shallow = pix[corners[:, 2] < 1.0, 1].mean()
    deep = pix[corners[:, 2] > 70.0, 1].mean()
    assert shallow < deep  # the probe face (z = 0) is at the top of the image
    lateral = project(cam, np.array([[-30.0, 0, 40], [30.0, 0, 40]]))[0]
    assert lateral[0, 0] < lateral[1, 0]  # +x to the right


def test_bad_inputs_raise_clear_errors(heart):
    vol = heart.volume
    cam = Camera.for_volume(vol, width=8, height=8)
    with pytest.raises(TypeError, match="volume"):
        render(np.zeros((4, 4, 4)), cam)
    with pytest.raises(TypeError, match="camera"):
        render(vol, "camera")
    with pytest.raises(ValueError, match="step_voxels"):
        render(vol, cam, step_voxels=0.0)
    with pytest.raises(ValueError, match="step_voxels"):
        render(vol, cam, step_voxels=float("nan"))
    with pytest.raises(TypeError, match="step_voxels"):
        render(vol, cam, step_voxels="1")
    with pytest.raises(ValueError, match="backend"):
        render(vol, cam, backend="cuda")
    with pytest.raises(ValueError, match="transfer"):
        render(vol, cam, transfer=np.zeros(10))
    with pytest.raises(ValueError, match="transfer"):
        render(vol, cam, transfer=np.full(256, 2.0))
    with pytest.raises(ValueError, match="window"):
        render(vol, cam, window=(100, 50))
    with pytest.raises(ValueError, match="early_termination"):
        render(vol, cam, early_termination=1.5)
    with pytest.raises(TypeError, match="empty_skip"):
        render(vol, cam, empty_skip="yes")
    with pytest.raises(ValueError, match="width"):
        Camera((0, 0, 0), (0, 1, 0), width=0, height=10)
    with pytest.raises(TypeError, match="height"):
        Camera((0, 0, 0), (0, 1, 0), width=10, height=2.5)
    with pytest.raises(ValueError, match="look_at_mm"):
        Camera((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="parallel"):
        Camera((0, 0, 0), (0, 0, 10), up=(0, 0, -1))
    with pytest.raises(ValueError, match="fov_y_deg"):
        Camera((0, 0, 0), (0, 1, 0), fov_y_deg=0)
    with pytest.raises(ValueError, match="eye_mm"):
        Camera((0, 0), (0, 1, 0))
    with pytest.raises(ValueError, match="points_mm"):
        project(cam, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="volume"):
        render(Volume.from_spacing(np.zeros((1, 4, 4), np.uint8), (1, 1, 1)), cam)
