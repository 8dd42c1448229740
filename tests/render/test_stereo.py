"""Stereo cameras (angle, disparity sign) and image composition."""

import math

import numpy as np
import pytest

from echoguide import Volume
from echoguide.render import (Camera, anaglyph, compose, project, render, render_stereo, side_by_side,
                              stereo_angle_rad, stereo_cameras, to_rgb, to_uint8, top_bottom)


def test_stereo_angle_formula():
    assert stereo_angle_rad(0.5, 63.0) == pytest.approx(2 * math.atan(31.5 / 500.0))
    assert math.degrees(stereo_angle_rad()) == pytest.approx(7.21, abs=0.01)
    with pytest.raises(ValueError, match="viewing_distance_m"):
        stereo_angle_rad(0.0)


def test_stereo_cameras_geometry():
    base = Camera((0.0, 200.0, 40.0), (0.0, 0.0, 40.0), width=32, height=24)
    left, right = stereo_cameras(base)
    alpha = stereo_angle_rad()
    for cam in (left, right):
        assert cam.look_at_mm == base.look_at_mm and cam.distance_mm == pytest.approx(base.distance_mm)
        assert math.acos(np.clip(cam.forward @ base.forward, -1, 1)) == pytest.approx(alpha / 2)
    assert math.acos(np.clip(left.forward @ right.forward, -1, 1)) == pytest.approx(alpha)
    # the left eye is on the screen-left side of the base eye
    assert (np.subtract(left.eye_mm, base.eye_mm) @ base.right) < 0 < (np.subtract(right.eye_mm, base.eye_mm) @ base.right)


def test_near_ball_has_crossed_disparity():
    """A ball nearer than the look-at point appears further right in the left view than in the right view.

    Derivation: left eye at c + D(-f cos h - r sin h), looking at c. A point c - f delta (delta > 0, towards the
    viewer) has left-camera x = delta sin h > 0 (right of centre) and right-camera x = -delta sin h.
    """
    n = 40
    vox = np.zeros((n, n, n), dtype=np.uint8)
    vol = Volume.from_spacing(vox, (1.0, 1.0, 1.0))
    c = np.asarray(vol.center_mm)
    base = Camera.orbit(c, 120.0, 0.0, 0.0, width=64, height=48, fov_y_deg=30.0)
    near = c - 12.0 * base.forward  # 12 mm towards the viewer
    far = c + 12.0 * base.forward
    ijk = np.rint(vol.ijk_from_us_points(np.stack([near, far]))).astype(int)
    kk, jj, ii = np.mgrid[0:n, 0:n, 0:n]
    data = np.zeros_like(vox)
    data[(ii - ijk[0, 0]) ** 2 + (jj - ijk[0, 1]) ** 2 + (kk - ijk[0, 2]) ** 2 <= 4] = 255
    ball = Volume(data, vol.us_from_ijk)
    pair = render_stereo(ball, base)

    def centroid_col(img):
        w = img.astype(float)
        return float((w.sum(axis=0) * np.arange(w.shape[1])).sum() / w.sum())

    col_l, col_r = centroid_col(pair.left.image), centroid_col(pair.right.image)
    assert col_l - col_r > 1.0  # crossed disparity, several pixels here
    lcam, rcam = stereo_cameras(base)
    pl, pr = project(lcam, near)[0][0, 0], project(rcam, near)[0][0, 0]
    assert pl - pr > 1.0 and abs((pl - pr) - (col_l - col_r)) < 1.0
    fl, fr = project(lcam, far)[0][0, 0], project(rcam, far)[0][0, 0]
    assert fl < fr  # a farther point: uncrossed
    cl, cr = project(lcam, c)[0][0], project(rcam, c)[0][0]
    np.testing.assert_allclose(cl, cr, atol=1e-9)  # zero disparity at the look-at point


def test_render_stereo_matches_two_renders():
    rng = np.random.default_rng(1)
    vol = Volume.from_spacing(rng.integers(0, 40, (16, 12, 14), dtype=np.uint8), (1.0, 1.2, 0.8))
    cam = Camera.for_volume(vol, width=20, height=16)
    pair = render_stereo(vol, cam, early_termination=True)
    lcam, rcam = stereo_cameras(cam)
    np.testing.assert_array_equal(pair.left.image, render(vol, lcam, early_termination=True).image)
    np.testing.assert_array_equal(pair.right.image, render(vol, rcam, early_termination=True).image)


def test_compositions():
    left = np.zeros((4, 5), np.float32)
    right = np.ones((4, 5), np.float32)
    left[1, 2] = 0.5
    assert to_uint8(left)[1, 2] == 128 and to_uint8(right).dtype == np.uint8
    sbs = side_by_side(left, right)
    assert sbs.shape == (4, 10, 3) and sbs.dtype == np.uint8
    assert np.all(sbs[:, :5] == to_rgb(left)) and np.all(sbs[:, 5:] == 255)
    tb = top_bottom(left, right)
    assert tb.shape == (8, 5, 3) and np.all(tb[4:] == 255) and tb[1, 2, 0] == 128
    an = anaglyph(left, right)
    assert an.shape == (4, 5, 3)
    assert np.all(an[..., 0] == to_uint8(left)) and np.all(an[..., 1:] == 255)
    assert compose("mono", left).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="same shape"):
        side_by_side(left, np.zeros((3, 5), np.float32))
    with pytest.raises(ValueError, match="mode"):
        compose("hologram", left, right)
    with pytest.raises(TypeError, match="image"):
        to_uint8(np.zeros((2, 2), np.int64))
