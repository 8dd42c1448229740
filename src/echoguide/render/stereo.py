"""Stereo pairs (thesis section 2.1, Fig. 2.1) and their composition for stereo displays.

The two eyes are the base camera's eye rotated about the look-at point, about
the camera's screen-up axis, by ``-alpha/2`` (left eye, towards screen-left) and
``+alpha/2`` (right eye), with

    alpha = 2 * atan(eye_separation / 2 / viewing_distance)

so the look-at point appears at the viewing distance (thesis: 0.5 m, the
distance between the surgeon's eyes and hands; 63 mm eye separation gives
alpha = 7.21 deg). Both eyes keep looking at the look-at point (toe-in), so
it has zero disparity; a point nearer than it appears further right in the
left view than in the right view (crossed disparity), a farther point
further left.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from echoguide.render.camera import Camera, _check_camera
from echoguide.render.raycast import (Rendering, _check_depth_range, _check_options, _check_volume, _render_classified,
                                      classify)

__all__ = ["StereoRendering", "stereo_angle_rad", "stereo_cameras", "render_stereo", "to_uint8", "to_rgb",
           "side_by_side", "top_bottom", "anaglyph", "compose", "STEREO_MODES"]

STEREO_MODES = ("mono", "side-by-side", "top-bottom", "anaglyph")


@dataclasses.dataclass(frozen=True, eq=False)
class StereoRendering:
    """A left/right pair of :class:`Rendering` from :func:`stereo_cameras`."""

    left: Rendering
    right: Rendering

    @property
    def timestamp_s(self) -> float:
        return self.left.timestamp_s


def _positive(value, name):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be positive and finite, got {v}")
    return v


def stereo_angle_rad(viewing_distance_m=0.5, eye_separation_mm=63.0):
    """Angular separation ``alpha = 2 atan(eye_separation / 2 / viewing_distance)`` in radians."""
    d_mm = 1000.0 * _positive(viewing_distance_m, "viewing_distance_m")
    sep = _positive(eye_separation_mm, "eye_separation_mm")
    return 2.0 * math.atan(sep / 2.0 / d_mm)


def stereo_cameras(base_camera, *, viewing_distance_m=0.5, eye_separation_mm=63.0):
    """Left and right eye cameras rotated about the look-at point by -/+ alpha/2.

    Parameters
    ----------
    base_camera : Camera
        The "cyclopean" view; its eye-to-look-at distance is kept.
    viewing_distance_m : float
        Distance (m) at which the look-at point should appear (> 0).
    eye_separation_mm : float
        Interocular distance, mm (> 0).

    Returns
    -------
    (Camera, Camera)
        ``(left, right)``; same look-at, up, field of view and size.
    """
    _check_camera(base_camera, "base_camera")
    half = stereo_angle_rad(viewing_distance_m, eye_separation_mm) / 2.0
    look = np.asarray(base_camera.look_at_mm)
    dist = base_camera.distance_mm
    back = -base_camera.forward * math.cos(half)
    side = base_camera.right * math.sin(half)
    left = dataclasses.replace(base_camera, eye_mm=tuple(look + dist * (back - side)))
    right = dataclasses.replace(base_camera, eye_mm=tuple(look + dist * (back + side)))
    return left, right


def render_stereo(volume, camera=None, *, viewing_distance_m=0.5, eye_separation_mm=63.0, step_voxels=1.0,
                  transfer=None, window=None, early_termination=None, empty_skip=False, backend="numba",
                  hit_opacity=0.5, depth_range_mm=None):
    """Render both eyes of :func:`stereo_cameras` (the volume is classified once).

    Parameters are those of :func:`stereo_cameras` and :func:`~echoguide.render.render`;
    ``camera`` defaults to :meth:`Camera.for_volume`.

    Returns
    -------
    StereoRendering
    """
    _check_volume(volume)
    if camera is None:
        camera = Camera.for_volume(volume)
    left_cam, right_cam = stereo_cameras(camera, viewing_distance_m=viewing_distance_m,
                                         eye_separation_mm=eye_separation_mm)
    step_voxels, term, empty_skip, hit_opacity = _check_options(step_voxels, early_termination, empty_skip,
                                                                 backend, hit_opacity)
    depth_range = _check_depth_range(depth_range_mm)
    vol = classify(volume, window=window, transfer=transfer)
    step_mm = step_voxels * float(np.min(volume.spacing_mm))
    return StereoRendering(*(_render_classified(vol, volume, cam, step_mm, term, empty_skip, backend, hit_opacity,
                                                depth_range) for cam in (left_cam, right_cam)))


# --------------------------------------------------------------------------- composition


def to_uint8(image):
    """Map a float image in [0, 1] (any shape; values clipped) to uint8 ``round(255 x)``; uint8 passes through."""
    if isinstance(image, Rendering):
        image = image.image
    arr = np.asarray(image)
    if arr.dtype == np.uint8:
        return arr.copy()
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"image must be a float array in [0, 1] or uint8, got dtype {arr.dtype}")
    return np.round(np.clip(np.nan_to_num(arr, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)


def to_rgb(image):
    """A Rendering, grey image (H, W) (float in [0, 1] or uint8) or RGB (H, W, 3) as uint8 (H, W, 3)."""
    arr = to_uint8(image)
    if arr.ndim == 2:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim == 3 and arr.shape[2] == 3:
        return arr
    raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {arr.shape}")


def _pair(left, right):
    lft, rgt = to_rgb(left), to_rgb(right)
    if lft.shape != rgt.shape:
        raise ValueError(f"left and right images must have the same shape, got {lft.shape} and {rgt.shape}")
    return lft, rgt


def side_by_side(left, right):
    """Left image | right image: uint8 RGB (H, 2W, 3) (parallel-view / SBS 3D displays)."""
    lft, rgt = _pair(left, right)
    return np.concatenate([lft, rgt], axis=1)


def top_bottom(left, right):
    """Left image above the right image: uint8 RGB (2H, W, 3)."""
    lft, rgt = _pair(left, right)
    return np.concatenate([lft, rgt], axis=0)


def anaglyph(left, right):
    """Red-cyan anaglyph: red from the left eye, green and blue from the right; uint8 RGB (H, W, 3).

    Grey inputs give the classic grey anaglyph; for RGB inputs the left's red
    channel and the right's green and blue channels are used (so overlays in
    colours with both red and green/blue, e.g. yellow or magenta, reach both eyes).
    """
    lft, rgt = _pair(left, right)
    out = rgt.copy()
    out[:, :, 0] = lft[:, :, 0]
    return out


def compose(mode, left, right=None):
    """Compose per :data:`STEREO_MODES`: ``"mono"`` returns ``left`` as RGB."""
    if mode == "mono":
        return to_rgb(left)
    if right is None:
        raise ValueError(f"mode {mode!r} needs a right image")
    funcs = {"side-by-side": side_by_side, "top-bottom": top_bottom, "anaglyph": anaglyph}
    if mode not in funcs:
        raise ValueError(f"mode must be one of {STEREO_MODES}, got {mode!r}")
    return funcs[mode](left, right)
