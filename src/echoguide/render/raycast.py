"""CPU reference ray caster: front-to-back compositing of a 3D ultrasound volume (thesis Eqs. 2.1-2.2).

One ray per pixel of a :class:`~echoguide.render.camera.Camera`. Each ray is
intersected with the volume's sampled box in voxel-index space (through
``volume.ijk_from_us``, so oblique affines work), sampled every
``step_voxels * min(spacing_mm)`` mm with trilinear interpolation from the
entry point until it leaves the box, and compounded front to back::

    i_{k+1} = i_k + (1 - o_k) I_k          (2.1)
    o_{k+1} = o_k + (1 - o_k) I_k          (2.2)

with ``i_0 = o_0 = 0``. Since both use the same ``I_k``, ``i == o`` for every
ray: the picture is the accumulated opacity, as in the thesis.

The sample value ``I_k`` is the *classified* voxel value, interpolated
(pre-classification): each voxel ``v`` is normalised to ``u`` in [0, 1]
(``v / 255`` for uint8, ``v / 65535`` for uint16, ``v / 32767`` clipped for
int16, ``v`` clipped for float32; or ``clip((v - low) / (high - low), 0, 1)``
with ``window=(low, high)`` in voxel units), then mapped by the transfer
function (identity by default). Note that the picture depends on the step:
there is no opacity correction, exactly as Eqs. 2.1-2.2 are written.

``depth_range_mm=(near, far)`` limits every ray to the slab of beam depths
``near <= z <= far`` (``z`` in the us frame: the distance from the plane of the
transducer face, +z along the beam), so a bright layer under the probe (the
chest wall) can be cut away; the samples start on the near plane. The browser
viewer's depth range is exactly this.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers

import numpy as np

from echoguide.render import _raycast_kernels as _k
from echoguide.render.camera import Camera, _check_camera, rays
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["Rendering", "render", "classify", "ultrasound_transfer", "piecewise_transfer", "DEFAULT_EARLY_TERMINATION",
           "BACKENDS"]

BACKENDS = ("numba", "numpy")

#: Threshold on the remaining transmittance ``1 - o`` used by ``early_termination=True``. The samples
#: a terminated ray skips could add at most ``1 - o`` to ``i`` and ``o``; 0.5/255 keeps every pixel
#: within half a grey level of the full ray.
DEFAULT_EARLY_TERMINATION = 0.5 / 255.0


@dataclasses.dataclass(frozen=True, eq=False)
class Rendering:
    """One ray-cast image.

    Attributes
    ----------
    image : ndarray, float32, shape (height, width)
        Compounded intensity ``i`` in [0, 1] (Eq. 2.1); row 0 at the top.
    opacity : ndarray, float32, shape (height, width)
        Compounded opacity ``o`` in [0, 1] (Eq. 2.2).
    first_hit_depth_mm : ndarray, float32, shape (height, width)
        Distance from the eye (mm) of the first sample after which the
        opacity exceeds ``hit_opacity``; ``inf`` where it never does (and
        for rays that miss the volume). Used for overlay occlusion.
    camera : Camera
        The camera that produced it.
    timestamp_s : float
        Timestamp of the rendered volume.
    """

    image: np.ndarray
    opacity: np.ndarray
    first_hit_depth_mm: np.ndarray
    camera: Camera
    timestamp_s: float = 0.0

    @property
    def shape(self):
        """``(height, width)``."""
        return self.image.shape


def piecewise_transfer(points):
    """A 256-entry LUT, piecewise linear through control points ``[(u, I), ...]``.

    Parameters
    ----------
    points : sequence of (float, float)
        Normalised value ``u`` in [0, 1] (strictly increasing) and sample
        opacity ``I`` in [0, 1]; constant beyond the first and last points.

    Returns
    -------
    ndarray, float32, shape (256,)
        Entry ``n`` is ``I`` at ``u = n / 255``.
    """
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("points must be a sequence of (u, I) pairs of real numbers") from exc
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 1:
        raise ValueError(f"points must have shape (n, 2) with n >= 1, got {pts.shape}")
    if not np.all(np.isfinite(pts)) or pts.min() < 0.0 or pts.max() > 1.0:
        raise ValueError("points: u and I must be finite and in [0, 1]")
    if np.any(np.diff(pts[:, 0]) <= 0.0):
        raise ValueError("points: u must be strictly increasing")
    return np.interp(np.arange(256) / 255.0, pts[:, 0], pts[:, 1]).astype(np.float32)


def ultrasound_transfer(*, tissue=(0.50, 0.72), tissue_opacity=0.02, bright=(0.72, 0.88), bright_opacity=0.6):
    """Default opacity LUT for echo data: blood and speckle transparent, tissue faint, metal opaque.

    Two linear ramps of the normalised value ``u`` (uint8: ``v / 255``):
    0 below ``tissue[0]``, rising to ``tissue_opacity`` at ``tissue[1]``
    (myocardium, semi-transparent: ~25 one-voxel samples through a wall give
    ~40 % opacity), then rising from ``bright[0]`` to ``bright_opacity`` at
    ``bright[1]`` (instrument, strings: opaque within a few samples).

    Returns
    -------
    ndarray, float32, shape (256,)
    """
    (t0, t1), (b0, b1) = tissue, bright
    if not 0.0 <= t0 < t1 <= b0 < b1 <= 1.0:
        raise ValueError(f"need 0 <= tissue[0] < tissue[1] <= bright[0] < bright[1] <= 1, got tissue={tissue}, "
                         f"bright={bright}")
    if not 0.0 <= tissue_opacity <= bright_opacity <= 1.0:
        raise ValueError("need 0 <= tissue_opacity <= bright_opacity <= 1")
    pts = [(0.0, 0.0), (t0, 0.0), (t1, tissue_opacity), (b0, tissue_opacity), (b1, bright_opacity),
           (1.0, bright_opacity)]
    unique = [p for n, p in enumerate(pts) if n == 0 or p[0] > pts[n - 1][0]]
    return piecewise_transfer(unique)


def _check_window(window):
    if window is None:
        return None
    try:
        lo, hi = (float(x) for x in window)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"window must be None or a (low, high) pair of voxel values, got {window!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)) or not hi > lo:
        raise ValueError(f"window must be (low, high) with finite low < high, got {window!r}")
    return lo, hi


def _check_transfer(transfer):
    if transfer is None or callable(transfer):
        return transfer
    try:
        lut = np.asarray(transfer, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("transfer must be None, a callable or a 256-entry LUT of floats in [0, 1]") from exc
    if lut.shape != (256,):
        raise ValueError(f"transfer LUT must have shape (256,), got {lut.shape}")
    if not np.all(np.isfinite(lut)) or lut.min() < 0.0 or lut.max() > 1.0:
        raise ValueError("transfer LUT values must be finite and in [0, 1]")
    return lut


def _normalise(values, dtype, window):
    v = np.asarray(values, dtype=np.float64)
    if window is not None:
        lo, hi = window
        return np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    if dtype == np.uint8:
        return v / 255.0
    if dtype == np.uint16:
        return v / 65535.0
    if dtype == np.int16:
        return np.clip(v / 32767.0, 0.0, 1.0)
    return np.clip(v, 0.0, 1.0)


def _apply_transfer(u, transfer):
    if transfer is None:
        return u
    if callable(transfer):
        out = np.asarray(transfer(u), dtype=np.float64)
        if out.shape != u.shape:
            raise ValueError(f"transfer callable must return an array of the input's shape {u.shape}, "
                             f"got {out.shape}")
        if not np.all(np.isfinite(out)) or out.min(initial=0.0) < 0.0 or out.max(initial=0.0) > 1.0:
            raise ValueError("transfer callable must return finite values in [0, 1]")
        return out
    return np.interp(u * 255.0, np.arange(256.0), transfer)


def classify(volume, *, window=None, transfer=None):
    """Per-voxel sample values ``I`` (normalise, window/level, transfer function).

    Parameters
    ----------
    volume : Volume
    window : (low, high) or None
        Voxel values mapped to 0 and 1 (linear between, clipped); level is
        ``(low + high) / 2``, width ``high - low``. None: the dtype's
        natural normalisation (``v / 255`` for uint8).
    transfer : None, (256,) array_like or callable
        Opacity transfer function of the normalised value ``u``: a LUT
        (entry ``n`` at ``u = n / 255``, linear in between) or a vectorised
        callable ``f(u) -> I`` with values in [0, 1]. None: ``I = u``.

    Returns
    -------
    ndarray, float32, shape (nz, ny, nx)
        C-contiguous classified volume.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be an echoguide.Volume, got {type(volume).__name__}")
    window = _check_window(window)
    transfer = _check_transfer(transfer)
    vox = volume.voxels
    if vox.dtype == np.uint8:
        table = _apply_transfer(_normalise(np.arange(256), vox.dtype, window), transfer).astype(np.float32)
        return np.ascontiguousarray(table[vox])
    return np.ascontiguousarray(_apply_transfer(_normalise(vox, vox.dtype, window), transfer), dtype=np.float32)


def _check_options(step_voxels, early_termination, empty_skip, backend, hit_opacity):
    if isinstance(step_voxels, bool) or not isinstance(step_voxels, numbers.Real):
        raise TypeError(f"step_voxels must be a real number, got {type(step_voxels).__name__}")
    step_voxels = float(step_voxels)
    if not (math.isfinite(step_voxels) and 0.01 <= step_voxels <= 100.0):
        raise ValueError(f"step_voxels must be in [0.01, 100] voxels, got {step_voxels}")
    if early_termination is None or early_termination is False:
        term = 0.0
    elif early_termination is True:
        term = DEFAULT_EARLY_TERMINATION
    elif isinstance(early_termination, numbers.Real):
        term = float(early_termination)
        if not 0.0 <= term < 1.0:
            raise ValueError(f"early_termination threshold must be in [0, 1), got {term}")
    else:
        raise TypeError(f"early_termination must be None, a bool or a float threshold, "
                        f"got {type(early_termination).__name__}")
    if not isinstance(empty_skip, (bool, np.bool_)):
        raise TypeError(f"empty_skip must be a bool, got {type(empty_skip).__name__}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if isinstance(hit_opacity, bool) or not isinstance(hit_opacity, numbers.Real) or not 0.0 <= hit_opacity < 1.0:
        raise ValueError(f"hit_opacity must be a real number in [0, 1), got {hit_opacity!r}")
    return step_voxels, term, bool(empty_skip), float(hit_opacity)


def _check_depth_range(depth_range_mm):
    """None or a ``(near, far)`` pair of finite depths in mm with near < far."""
    if depth_range_mm is None:
        return None
    try:
        near, far = (float(x) for x in depth_range_mm)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"depth_range_mm must be None or a (near, far) pair of depths in mm, "
                        f"got {depth_range_mm!r}") from exc
    if not (math.isfinite(near) and math.isfinite(far) and near < far):
        raise ValueError(f"depth_range_mm must be (near, far) with finite near < far, got {depth_range_mm!r}")
    return near, far


def _check_volume(volume):
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be an echoguide.Volume, got {type(volume).__name__}")
    if min(volume.voxels.shape) < 2:
        raise ValueError(f"volume must have at least 2 voxels along every axis, got shape {volume.voxels.shape}")
    return volume


def _render_classified(vol, volume, camera, step_mm, term, empty_skip, backend, hit_opacity, depth_range=None):
    """Render an already classified float32 volume (shared by :func:`render` and stereo)."""
    A = np.ascontiguousarray(volume.ijk_from_us, dtype=np.float64)
    h, w = camera.height, camera.width
    if backend == "numba":
        image = np.empty((h, w), dtype=np.float32)
        opacity = np.empty((h, w), dtype=np.float32)
        depth = np.empty((h, w), dtype=np.float32)
        bricks = _k.brick_max(vol, _k.BRICK) if empty_skip else np.ones((1, 1, 1), dtype=np.float32)
        near, far = depth_range if depth_range is not None else (0.0, 0.0)
        _k.raycast_pinhole(vol, A, np.asarray(camera.eye_mm), camera.forward, camera.right, camera.true_up,
                           camera.tan_half_fov, w, h, step_mm, term, hit_opacity, bricks, empty_skip,
                           depth_range is not None, near, far, image, opacity, depth)
    else:  # numpy reference; empty-space skipping is exact, so the reference ignores it
        origins, directions = rays(camera)
        i, o, t = _k.raycast_reference(vol, A, origins.reshape(-1, 3), directions.reshape(-1, 3), step_mm, term,
                                       hit_opacity, depth_range)
        image = i.reshape(h, w).astype(np.float32)
        opacity = o.reshape(h, w).astype(np.float32)
        depth = t.reshape(h, w).astype(np.float32)
    np.clip(image, 0.0, 1.0, out=image)
    np.clip(opacity, 0.0, 1.0, out=opacity)
    for a in (image, opacity, depth):
        a.flags.writeable = False
    return Rendering(image, opacity, depth, camera, float(volume.timestamp_s))


def render(volume, camera=None, *, step_voxels=1.0, transfer=None, window=None, early_termination=None,
           empty_skip=False, backend="numba", hit_opacity=0.5, depth_range_mm=None):
    """Ray-cast a volume with front-to-back compositing (thesis Eqs. 2.1-2.2).

    Parameters
    ----------
    volume : Volume
        Voxels (nz, ny, nx), at least 2 along every axis, any oblique affine.
    camera : Camera, optional
        Pinhole camera in the us frame; default :meth:`Camera.for_volume` (640 x 480).
    step_voxels : float, optional
        Sampling distance in voxels of the smallest spacing:
        ``step_mm = step_voxels * min(volume.spacing_mm)``; in [0.01, 100].
    transfer : None, (256,) array_like or callable, optional
        Opacity transfer function of the normalised voxel value (see
        :func:`classify`; :func:`ultrasound_transfer` makes a good one).
    window : (low, high), optional
        Window/level in voxel units, applied before ``transfer``.
    early_termination : None, bool or float, optional
        Stop a ray once its remaining transmittance ``1 - o`` is at most this
        threshold (``True``: :data:`DEFAULT_EARLY_TERMINATION` = 0.5/255, so no
        pixel changes by more than half a grey level). None/False: never.
    empty_skip : bool, optional
        Skip 8^3-voxel bricks whose classified values (dilated by one voxel)
        are all zero. Exact: the result is unchanged.
    backend : {"numba", "numpy"}
        ``"numba"``: parallel kernel over image rows; ``"numpy"``: the plain
        reference (vectorised over rays, slow).
    hit_opacity : float, optional
        Opacity defining ``first_hit_depth_mm`` (default 0.5).
    depth_range_mm : (float, float), optional
        ``(near, far)``: render only the beam depths ``near <= z <= far`` (us frame, mm); None: all.

    Returns
    -------
    Rendering
        ``image``, ``opacity``, ``first_hit_depth_mm`` of shape (camera.height, camera.width).

    Raises
    ------
    TypeError, ValueError
        On a bad argument (the message names it).
    """
    _check_volume(volume)
    if camera is None:
        camera = Camera.for_volume(volume)
    _check_camera(camera)
    step_voxels, term, empty_skip, hit_opacity = _check_options(step_voxels, early_termination, empty_skip,
                                                                 backend, hit_opacity)
    depth_range = _check_depth_range(depth_range_mm)
    vol = classify(volume, window=window, transfer=transfer)
    step_mm = step_voxels * float(np.min(volume.spacing_mm))
    return _render_classified(vol, volume, camera, step_mm, term, empty_skip, backend, hit_opacity, depth_range)
