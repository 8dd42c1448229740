"""Guidance overlays drawn over a rendering with its own camera, dimmed where the volume occludes them.

Primitives (all positions mm in the us frame):

* instrument axis: a line from the tip back along the direction (tip -> handle)
  for ``instrument_length_mm``, and the tip as a dot;
* target: a cross along its two string directions (+/- ``cross_half_length_mm``)
  and its normal as an arrow of ``normal_length_mm``;
* robot port: a ring with a centre dot.

Each primitive is sampled densely in 3D (about 3 samples per pixel of its
projection), each sample projected with :func:`~echoguide.render.camera.project`
and splatted as a disc of ``line_width_px``. A sample is *occluded* when its
depth (distance from the eye) exceeds the rendering's ``first_hit_depth_mm``
at its pixel by more than ``depth_tolerance_mm``; occluded samples are drawn
with ``occluded_alpha`` (default 35 %), visible ones fully opaque. Pure numpy.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from echoguide.render.camera import _check_camera, project
from echoguide.render.raycast import Rendering

__all__ = ["Overlays", "OverlayStyle", "draw_overlays", "draw_segment_3d", "draw_point_3d"]


def _opt_vec(value, name, unit=False):
    if value is None:
        return None
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a (3,) array of real numbers, got {type(value).__name__}") from exc
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    if unit:
        n = float(np.linalg.norm(arr))
        if not n > 0.0:
            raise ValueError(f"{name} must be a non-zero direction")
        arr = arr / n
    arr.flags.writeable = False
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Overlays:
    """What to draw; every field optional (None: not drawn). mm / unit vectors in the us frame.

    Attributes
    ----------
    instrument_tip_mm : (3,) ndarray or None
    instrument_direction : (3,) ndarray or None
        Unit axis, tip -> handle (normalised on construction).
    target_position_mm, target_normal, target_direction1, target_direction2 : (3,) ndarray or None
    port_mm : (3,) ndarray or None
        Robot port (entry point through the heart wall).
    """

    instrument_tip_mm: np.ndarray | None = None
    instrument_direction: np.ndarray | None = None
    target_position_mm: np.ndarray | None = None
    target_normal: np.ndarray | None = None
    target_direction1: np.ndarray | None = None
    target_direction2: np.ndarray | None = None
    port_mm: np.ndarray | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            unit = f.name in ("instrument_direction", "target_normal", "target_direction1", "target_direction2")
            object.__setattr__(self, f.name, _opt_vec(getattr(self, f.name), f.name, unit))

    @classmethod
    def from_truth(cls, truth, *, port_mm=None):
        """From a ``FrameTruth``, a recording sidecar frame (dict) or any object with those fields.

        Reads ``instrument_tip_mm``, ``instrument_direction``, ``target_position_mm``,
        ``target_normal``, ``target_direction1``, ``target_direction2`` (missing or None: not drawn),
        and ``port_mm`` if present (the keyword overrides it).
        """
        def get(name):
            if isinstance(truth, Mapping):
                return truth.get(name)
            return getattr(truth, name, None)

        return cls(get("instrument_tip_mm"), get("instrument_direction"), get("target_position_mm"),
                   get("target_normal"), get("target_direction1"), get("target_direction2"),
                   port_mm if port_mm is not None else get("port_mm"))

    @classmethod
    def from_poses(cls, instrument=None, target=None, *, port_mm=None):
        """From tracker poses (``InstrumentPose.tip_mm/direction``, ``TargetPose.position_mm/normal/...``).

        A pose whose ``found`` attribute is False is not drawn.
        """
        kw = {}
        if instrument is not None and getattr(instrument, "found", True):
            kw.update(instrument_tip_mm=instrument.tip_mm, instrument_direction=instrument.direction)
        if target is not None and getattr(target, "found", True):
            kw.update(target_position_mm=target.position_mm, target_normal=getattr(target, "normal", None),
                      target_direction1=getattr(target, "direction1", None),
                      target_direction2=getattr(target, "direction2", None))
        return cls(port_mm=port_mm, **kw)


@dataclasses.dataclass(frozen=True)
class OverlayStyle:
    """Sizes, colours (RGB uint8) and occlusion settings of :func:`draw_overlays`.

    Default colours have a red *and* a green/blue component, so they reach
    both eyes of a red-cyan anaglyph.
    """

    instrument_length_mm: float = 40.0
    cross_half_length_mm: float = 7.0
    normal_length_mm: float = 10.0
    line_width_px: float = 2.0
    point_radius_px: float = 4.0
    arrow_head_px: float = 8.0
    occluded_alpha: float = 0.35
    depth_tolerance_mm: float = 3.0
    instrument_color: tuple = (255, 230, 40)
    target_color: tuple = (255, 70, 255)
    normal_color: tuple = (255, 150, 60)
    port_color: tuple = (240, 240, 240)

    def __post_init__(self):
        for name in ("instrument_length_mm", "cross_half_length_mm", "normal_length_mm", "line_width_px",
                     "point_radius_px", "arrow_head_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not 0.0 <= float(self.occluded_alpha) <= 1.0:
            raise ValueError(f"occluded_alpha must be in [0, 1], got {self.occluded_alpha}")
        if not float(self.depth_tolerance_mm) >= 0.0:
            raise ValueError(f"depth_tolerance_mm must be >= 0, got {self.depth_tolerance_mm}")
        for name in ("instrument_color", "target_color", "normal_color", "port_color"):
            c = getattr(self, name)
            if len(c) != 3 or not all(0 <= int(x) <= 255 for x in c):
                raise ValueError(f"{name} must be an (r, g, b) triple of 0..255, got {c!r}")


class _Layer:
    """Per-colour alpha accumulator over an (H, W) image."""

    def __init__(self, shape):
        self.alpha = np.zeros(shape, dtype=np.float32)

    def splat(self, pix, alpha, radius):
        """Discs of ``radius`` px at ``pix`` (N, 2) [col, row] with per-point ``alpha`` (N,)."""
        ok = np.all(np.isfinite(pix), axis=1)
        pix, alpha = pix[ok], alpha[ok]
        if pix.size == 0:
            return
        r = max(float(radius), 0.5)
        n = int(math.ceil(r))
        oy, ox = np.mgrid[-n:n + 1, -n:n + 1]
        inside = ox * ox + oy * oy <= r * r + 1e-9
        ox, oy = ox[inside], oy[inside]
        h, w = self.alpha.shape
        cols = np.rint(pix[:, 0])[:, None].astype(np.int64) + ox[None, :]
        rows = np.rint(pix[:, 1])[:, None].astype(np.int64) + oy[None, :]
        a = np.broadcast_to(alpha[:, None], cols.shape)
        keep = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        np.maximum.at(self.alpha, (rows[keep], cols[keep]), a[keep].astype(np.float32))


def _visibility_alpha(camera, rendering, points, style):
    pix, depth = project(camera, points)
    alpha = np.ones(len(points), dtype=np.float32)
    if rendering is not None:
        h, w = rendering.first_hit_depth_mm.shape
        c = np.rint(pix[:, 0])
        r = np.rint(pix[:, 1])
        on = np.isfinite(c) & np.isfinite(r) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
        hit = np.full(len(points), np.inf)
        hit[on] = rendering.first_hit_depth_mm[r[on].astype(np.int64), c[on].astype(np.int64)]
        behind = depth > hit + style.depth_tolerance_mm
        alpha[behind] = style.occluded_alpha
    return pix, alpha


def _segment_samples(camera, a, b):
    pa, _ = project(camera, np.stack([a, b]))
    if np.all(np.isfinite(pa)):
        n = int(min(max(3.0 * float(np.linalg.norm(pa[1] - pa[0])), 2.0), 20000))
    else:
        n = 2000
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a[None, :] * (1.0 - t) + b[None, :] * t


def draw_segment_3d(layer, camera, a_mm, b_mm, rendering, style):
    """Splat the 3D segment ``a -> b`` into ``layer`` with occlusion-dependent alpha."""
    pts = _segment_samples(camera, np.asarray(a_mm, float), np.asarray(b_mm, float))
    pix, alpha = _visibility_alpha(camera, rendering, pts, style)
    layer.splat(pix, alpha, style.line_width_px / 2.0)


def draw_point_3d(layer, camera, p_mm, rendering, style, radius_px=None, ring=False):
    """Splat a dot (or a ring) at the projection of ``p_mm``."""
    pix, alpha = _visibility_alpha(camera, rendering, np.asarray(p_mm, float)[None, :], style)
    if not np.all(np.isfinite(pix)):
        return
    r = style.point_radius_px if radius_px is None else radius_px
    if ring:
        ang = np.linspace(0.0, 2 * np.pi, max(int(12 * r), 16), endpoint=False)
        circle = pix + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        layer.splat(circle, np.full(len(circle), alpha[0], np.float32), style.line_width_px / 2.0)
        layer.splat(pix, alpha, 1.0)
    else:
        layer.splat(pix, alpha, r)


def _arrow_head(layer, camera, base_mm, tip_mm, rendering, style):
    """Two 2D barbs at the projected tip of an arrow, alpha of the 3D tip."""
    pix, alpha = _visibility_alpha(camera, rendering, np.stack([base_mm, tip_mm]), style)
    if not np.all(np.isfinite(pix)):
        return
    d = pix[1] - pix[0]
    n = float(np.linalg.norm(d))
    if n < 1e-6:
        return
    d /= n
    for ang in (math.radians(150), -math.radians(150)):
        c, s = math.cos(ang), math.sin(ang)
        barb = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        t = np.linspace(0.0, style.arrow_head_px, max(int(3 * style.arrow_head_px), 2))[:, None]
        pts = pix[1][None, :] + t * barb[None, :]
        layer.splat(pts, np.full(len(pts), alpha[1], np.float32), style.line_width_px / 2.0)


def draw_overlays(image, camera, overlays, *, rendering=None, style=None):
    """Draw the overlays onto a copy of an RGB image rendered with ``camera``.

    Parameters
    ----------
    image : ndarray, uint8, shape (H, W, 3)
        The picture (e.g. ``to_rgb(rendering)``), ``H, W = camera.height, camera.width``.
    camera : Camera
        The camera of the picture.
    overlays : Overlays
    rendering : Rendering, optional
        Source of ``first_hit_depth_mm`` for occlusion; None: everything fully visible.
    style : OverlayStyle, optional

    Returns
    -------
    ndarray, uint8, shape (H, W, 3)
        A new image.
    """
    _check_camera(camera)
    img = np.asarray(image)
    if not isinstance(image, np.ndarray) or img.dtype != np.uint8:
        raise TypeError("image must be a uint8 numpy array of shape (H, W, 3)")
    if img.shape != (camera.height, camera.width, 3):
        raise ValueError(f"image must have shape {(camera.height, camera.width, 3)} (the camera's), "
                         f"got {img.shape}")
    if not isinstance(overlays, Overlays):
        raise TypeError(f"overlays must be an Overlays, got {type(overlays).__name__}")
    if rendering is not None:
        if not isinstance(rendering, Rendering):
            raise TypeError(f"rendering must be a Rendering or None, got {type(rendering).__name__}")
        if rendering.first_hit_depth_mm.shape != img.shape[:2]:
            raise ValueError(f"rendering shape {rendering.first_hit_depth_mm.shape} does not match the image "
                             f"{img.shape[:2]}")
    style = OverlayStyle() if style is None else style
    if not isinstance(style, OverlayStyle):
        raise TypeError(f"style must be an OverlayStyle, got {type(style).__name__}")
    ov = overlays
    layers = []  # (colour, layer) in drawing order
    shape = img.shape[:2]

    if ov.target_position_mm is not None:
        lay = _Layer(shape)
        p = ov.target_position_mm
        hl = style.cross_half_length_mm
        for d in (ov.target_direction1, ov.target_direction2):
            if d is not None:
                draw_segment_3d(lay, camera, p - hl * d, p + hl * d, rendering, style)
        draw_point_3d(lay, camera, p, rendering, style, radius_px=style.line_width_px)
        layers.append((style.target_color, lay))
        if ov.target_normal is not None:
            lay = _Layer(shape)
            tip = p + style.normal_length_mm * ov.target_normal
            draw_segment_3d(lay, camera, p, tip, rendering, style)
            _arrow_head(lay, camera, p, tip, rendering, style)
            layers.append((style.normal_color, lay))
    if ov.instrument_tip_mm is not None:
        lay = _Layer(shape)
        tip = ov.instrument_tip_mm
        if ov.instrument_direction is not None:
            draw_segment_3d(lay, camera, tip, tip + style.instrument_length_mm * ov.instrument_direction,
                            rendering, style)
        draw_point_3d(lay, camera, tip, rendering, style)
        layers.append((style.instrument_color, lay))
    if ov.port_mm is not None:
        lay = _Layer(shape)
        draw_point_3d(lay, camera, ov.port_mm, rendering, style, radius_px=2 * style.point_radius_px, ring=True)
        layers.append((style.port_color, lay))

    out = img.astype(np.float32)
    for color, lay in layers:
        a = lay.alpha[:, :, None]
        out = out * (1.0 - a) + np.asarray(color, np.float32)[None, None, :] * a
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
