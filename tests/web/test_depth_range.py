"""The viewer's depth range in the CPU reference renderer (``render(..., depth_range_mm=(near, far))``).

The browser tests compare the page's WebGL2 picture against this reference with the depth range active
(test_viewer.py); here the reference itself: the default range is the unclipped picture, the numba kernel
equals the plain-numpy reference with a clip, and the clip removes exactly what lies outside the range.
"""

from __future__ import annotations

import numpy as np
import pytest
from echoguide import Volume
from echoguide.render import Camera, render, render_stereo, ultrasound_transfer
from echoguide.web.hub import DEPTH_MAX_MM

from web_support import make_test_volume


@pytest.fixture(scope="module")
def volume():
    return make_test_volume()


def _layers(*, layer=True, block=True):
    """A bright layer over the first 5 mm of depth (the chest wall) and a dimmer block at 15-25 mm (0.5 mm voxels)."""
    nx, ny, nz = 40, 30, 60
    z = (np.arange(nz) + 0.5) * 0.5
    vox = np.zeros((nz, ny, nx), dtype=np.uint8)
    if layer:
        vox[z < 5.0] = 240
    if block:
        vox[(z > 15.0) & (z < 25.0), 5:25, 10:30] = 170
    return Volume.from_spacing(vox, (0.5, 0.5, 0.5))


def test_default_range_is_the_unclipped_picture(volume):
    cam = Camera.for_volume(volume, width=96, height=72)
    lut = ultrasound_transfer()
    plain = render(volume, cam, transfer=lut, early_termination=True)
    default = render(volume, cam, transfer=lut, early_termination=True, depth_range_mm=(0.0, DEPTH_MAX_MM))
    np.testing.assert_array_equal(default.image, plain.image)
    np.testing.assert_array_equal(default.first_hit_depth_mm, plain.first_hit_depth_mm)


def test_numba_kernel_equals_numpy_reference_with_a_clip(volume):
    cam = Camera.for_volume(volume, width=48, height=36, azimuth_deg=35, elevation_deg=25)
    lut = ultrasound_transfer()
    for rng in [(14.0, 40.0), (0.0, 18.5), (30.0, 31.0)]:
        fast = render(volume, cam, transfer=lut, depth_range_mm=rng)
        ref = render(volume, cam, transfer=lut, depth_range_mm=rng, backend="numpy")
        np.testing.assert_allclose(fast.image, ref.image, atol=2e-5)
        finite = np.isfinite(ref.first_hit_depth_mm)
        np.testing.assert_array_equal(np.isfinite(fast.first_hit_depth_mm), finite)
        np.testing.assert_allclose(fast.first_hit_depth_mm[finite], ref.first_hit_depth_mm[finite], atol=1e-3)


def test_near_clip_removes_the_layer_under_the_probe():
    vol = _layers()
    cam = Camera.for_volume(vol, width=80, height=60, azimuth_deg=20, elevation_deg=80)  # from above the probe
    lut = ultrasound_transfer()
    full = render(vol, cam, transfer=lut).image
    layer_only = render(_layers(block=False), cam, transfer=lut).image
    block_only = render(_layers(layer=False), cam, transfer=lut).image
    layer, block = layer_only > 0.5, block_only > 0.2
    assert layer.mean() > 0.2 and block.mean() > 0.02 and layer[block].all()  # the layer lies over all of the block
    assert full[layer].mean() > 0.95  # and hides it in the full picture
    # with the near clip at 8 mm the layer (0-5 mm) is gone and the block behind it is what remains
    cut = render(vol, cam, transfer=lut, depth_range_mm=(8.0, DEPTH_MAX_MM)).image
    diff = np.abs(cut - block_only)
    print(f"near clip 8 mm vs the block alone: mean |difference| {diff.mean():.6f}, max {diff.max():.6f}")
    assert cut.max() > 0.2 and diff.max() < 0.01
    # a far clip at 5 mm leaves the layer only; a range between the two leaves nothing
    shallow = render(vol, cam, transfer=lut, depth_range_mm=(0.0, 5.0)).image
    assert np.abs(shallow - layer_only).mean() < 0.01
    empty = render(vol, cam, transfer=lut, depth_range_mm=(6.0, 14.0))
    assert empty.image.max() == 0.0 and np.isinf(empty.first_hit_depth_mm).all()


def test_stereo_takes_the_depth_range(volume):
    cam = Camera.for_volume(volume, width=48, height=36)
    lut = ultrasound_transfer()
    pair = render_stereo(volume, cam, transfer=lut, depth_range_mm=(20.0, 40.0))
    assert pair.left.image.max() > 0.1
    assert np.abs(pair.left.image - render_stereo(volume, cam, transfer=lut).left.image).mean() > 1e-3


@pytest.mark.parametrize("bad, exc, match", [((10.0, 5.0), ValueError, "near < far"),
                                             ((0.0, float("inf")), ValueError, "finite"),
                                             ("deep", TypeError, "depth_range_mm"),
                                             ((1.0, 2.0, 3.0), TypeError, "depth_range_mm")])
def test_bad_depth_range_is_refused(volume, bad, exc, match):
    with pytest.raises(exc, match=match):
        render(volume, Camera.for_volume(volume, width=8, height=6), depth_range_mm=bad)
