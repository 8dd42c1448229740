"""Overlays: positions match project(), occlusion dims primitives behind the first hit."""

import numpy as np
import pytest

from echoguide import Volume
from echoguide.render import Camera, Overlays, OverlayStyle, draw_overlays, project, render, to_rgb


def _scene():
    vox = np.zeros((30, 30, 30), dtype=np.uint8)
    vox[:, :, 14:16] = 255  # an opaque wall at i = 14..15 (x ~ 0 mm)
    vol = Volume.from_spacing(vox, (1.0, 1.0, 1.0), origin_mm=(-14.5, -14.5, 0.0))
    # look along +x, so the wall is between the eye and anything at x > 0
    c = np.asarray(vol.center_mm)
    cam = Camera(tuple(c - [100.0, 0, 0]), tuple(c), up=(0, 0, -1), fov_y_deg=30, width=48, height=48)
    return vol, cam


def test_occluded_primitive_is_dimmed():
    vol, cam = _scene()
    r = render(vol, cam)
    assert r.opacity[24, 24] > 0.99
    base = np.zeros((48, 48, 3), np.uint8)
    style = OverlayStyle(occluded_alpha=0.35, depth_tolerance_mm=1.0)
    front = np.array([-8.0, 0.0, 15.0])
    behind = np.array([8.0, 0.0, 15.0])
    out_f = draw_overlays(base, cam, Overlays(instrument_tip_mm=front), rendering=r, style=style)
    out_b = draw_overlays(base, cam, Overlays(instrument_tip_mm=behind), rendering=r, style=style)
    for p, out, expected in ((front, out_f, 1.0), (behind, out_b, 0.35)):
        col, row = np.rint(project(cam, p)[0][0]).astype(int)
        got = out[row, col].astype(float) / np.asarray(style.instrument_color, float)
        np.testing.assert_allclose(got[:2], expected, atol=0.01)
    # without a rendering nothing is occluded
    out_n = draw_overlays(base, cam, Overlays(instrument_tip_mm=behind), style=style)
    col, row = np.rint(project(cam, behind)[0][0]).astype(int)
    assert tuple(out_n[row, col]) == style.instrument_color


def test_primitives_drawn_where_projected():
    vol, cam = _scene()
    r = render(vol, cam)
    img = to_rgb(r)
    ov = Overlays(instrument_tip_mm=(-10.0, 2.0, 12.0), instrument_direction=(0.0, 0.0, 1.0),
                  target_position_mm=(-9.0, -3.0, 20.0), target_normal=(-1.0, 0.0, 0.0),
                  target_direction1=(0.0, 1.0, 0.0), target_direction2=(0.0, 0.0, 1.0), port_mm=(-5.0, 5.0, 5.0))
    out = draw_overlays(img, cam, ov, rendering=r)
    assert out.shape == img.shape and out.dtype == np.uint8
    style = OverlayStyle()
    # a point along the instrument axis, 20 mm from the tip, is painted in the instrument colour
    mid = np.array([-10.0, 2.0, 32.0])
    col, row = np.rint(project(cam, mid)[0][0]).astype(int)
    if 0 <= row < 48:
        assert tuple(out[row, col]) == style.instrument_color
    # the cross arm end (+7 mm along direction1) lies on the target colour
    arm = np.array([-9.0, -3.0 + 6.5, 20.0])
    col, row = np.rint(project(cam, arm)[0][0]).astype(int)
    assert tuple(out[row, col]) == style.target_color
    assert not np.array_equal(out, img)


def test_from_truth_and_poses():
    truth = {"instrument_tip_mm": [1, 2, 3], "instrument_direction": [0, 0, 2], "target_position_mm": [0, 0, 40],
             "target_normal": [0, 0, 1], "target_direction1": [1, 0, 0], "target_direction2": [0, 1, 0]}
    ov = Overlays.from_truth(truth)
    np.testing.assert_allclose(ov.instrument_direction, [0, 0, 1])
    assert ov.port_mm is None

    class Pose:
        found = True
        tip_mm = np.array([1.0, 2.0, 3.0])
        direction = np.array([0.0, 1.0, 0.0])

    ov2 = Overlays.from_poses(Pose(), None, port_mm=(0, 0, 5))
    np.testing.assert_allclose(ov2.instrument_tip_mm, [1, 2, 3])
    assert ov2.target_position_mm is None and ov2.port_mm is not None


def test_overlay_bad_inputs():
    vol, cam = _scene()
    img = np.zeros((48, 48, 3), np.uint8)
    with pytest.raises(ValueError, match="instrument_tip_mm"):
        Overlays(instrument_tip_mm=(1, 2))
    with pytest.raises(ValueError, match="instrument_direction"):
        Overlays(instrument_direction=(0, 0, 0))
    with pytest.raises(ValueError, match="image"):
        draw_overlays(np.zeros((10, 10, 3), np.uint8), cam, Overlays())
    with pytest.raises(TypeError, match="image"):
        draw_overlays(img.astype(float), cam, Overlays())
    with pytest.raises(TypeError, match="overlays"):
        draw_overlays(img, cam, {"instrument_tip_mm": (0, 0, 0)})
    with pytest.raises(ValueError, match="occluded_alpha"):
        OverlayStyle(occluded_alpha=2.0)
