"""The imaging geometry the trackers work in: beam directions and the imaged region of a volume.

A shaft's echo comes from the part of its rim that faces the beam, so "toward
the probe" at a point is the reverse of the beam direction there, not -z:
in a sector scan (and in a box-shaped volume scan-converted from one) the
beams diverge from the array's centre, by up to the sector's half angle.
A volume's :attr:`~echoguide.volume.Volume.field_of_view` says where its
beams come from where its source knows it; otherwise
:func:`infer_field_of_view` reads a sector from the data (its outside is
0) and takes a filled box for parallel beams.
"""

from __future__ import annotations

import math

import numpy as np

from echoguide.volume import LINEAR, FieldOfView, Volume

__all__ = ["infer_field_of_view", "field_of_view", "toward_probe", "cross_section_frame"]

#: voxels sampled per axis when inferring the imaged region (the angular extent of the echoes)
_INFER_STRIDE = 2


def infer_field_of_view(volume: Volume) -> FieldOfView:
    """The field of view of a volume whose source did not say, read from the data.

    A sector scan's outside is exactly 0: when every non-zero voxel lies in a
    pyramid from the us origin (the centre of the transducer face, where a
    phased matrix array steers its beams from) narrower than the box, the
    volume is that sector, its beams radial from the origin. When the echoes
    fill the box, it is taken as the thesis' scanners store their volumes: a
    scan-converted box with parallel beams along +z (``"linear"``); a source
    that knows better (a matrix array's box of diverging beams) says so with
    :attr:`~echoguide.volume.Volume.field_of_view`.
    """
    vox = volume.voxels[::_INFER_STRIDE, ::_INFER_STRIDE, ::_INFER_STRIDE]
    k, j, i = np.nonzero(vox)
    if k.size < 16:
        return LINEAR
    ijk = np.stack([i, j, k], axis=1).astype(np.float64) * _INFER_STRIDE
    p = volume.us_from_ijk_points(ijk)
    deep = p[:, 2] > 1e-6
    if not deep.all():
        return LINEAR  # echoes at or above the face: not a sector from the origin
    tx = float(np.max(np.abs(p[:, 0]) / p[:, 2]))
    ty = float(np.max(np.abs(p[:, 1]) / p[:, 2]))
    # A pyramid through the box's deepest edges has half angles atan(x_max / z_max), atan(y_max / z_max);
    # echoes wider than that (shallow voxels near the box's sides) mean the whole box is imaged.
    nz, ny, nx = volume.voxels.shape
    far = volume.us_from_ijk_points(np.array([[a, b, nz - 1] for a in (0, nx - 1) for b in (0, ny - 1)], float))
    z_max = float(far[:, 2].max())
    sx, sy, _ = volume.spacing_mm
    gx = float(np.max(np.abs(far[:, 0]))) / z_max
    gy = float(np.max(np.abs(far[:, 1]))) / z_max
    if tx > gx + 2 * (sx * _INFER_STRIDE) / z_max or ty > gy + 2 * (sy * _INFER_STRIDE) / z_max:
        return LINEAR
    ax = min(math.degrees(math.atan(tx)) + 0.5, 89.0)
    ay = min(math.degrees(math.atan(ty)) + 0.5, 89.0)
    return FieldOfView("sector", (0.0, 0.0, 0.0), (ax, ay))


def field_of_view(volume: Volume) -> FieldOfView:
    """The volume's own field of view, else :func:`infer_field_of_view`."""
    return volume.field_of_view if volume.field_of_view is not None else infer_field_of_view(volume)


def _unit3(v):
    """(v / |v|, |v|) of a 3-vector; v itself where |v| is 0."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return (v / n if n > 0 else v), n


def toward_probe(fov: FieldOfView, points_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Unit vectors perpendicular to ``direction`` pointing back along the beam at ``points_mm`` (..., 3).

    The rim of a shaft along ``direction`` that faces the beam at a point lies this way from its axis.
    Where the beam runs along the shaft (no perpendicular part), the x axis's perpendicular part is used.
    """
    d, _ = _unit3(np.asarray(direction, dtype=np.float64))
    p = np.asarray(points_mm, dtype=np.float64)
    if p.shape == (3,):  # one point (the trackers' hot path): no broadcasting machinery
        if fov.kind == "linear":
            perp = np.array([0.0, 0.0, -1.0]) + d[2] * d  # back - (back . d) d, with back . d = -d_z
        else:
            back = -fov.beam_directions(p)
            perp = back - float(back @ d) * d
        perp, n = _unit3(perp)
        if n > 1e-6:
            return perp
        return _fallback(d)
    if fov.kind == "linear":
        perp = np.broadcast_to(np.array([0.0, 0.0, -1.0]) + d[2] * d, p.shape)
    else:
        back = -fov.beam_directions(p)
        perp = back - (back @ d)[..., None] * d
    n = np.linalg.norm(perp, axis=-1, keepdims=True)
    return np.where(n > 1e-6, perp / np.where(n > 1e-6, n, 1.0), _fallback(d))


def _fallback(d):
    """The x axis made perpendicular to ``d`` (y where ``d`` is along x): for a beam along the shaft."""
    x, n = _unit3(np.array([1.0, 0.0, 0.0]) - d[0] * d)
    return x if n > 1e-9 else np.array([0.0, 1.0, 0.0])


def cross_section_frame(fov: FieldOfView, point_mm: np.ndarray, direction: np.ndarray):
    """(u, w) at ``point_mm``: u toward the probe along the beam there (:func:`toward_probe`), w = d x u."""
    d, _ = _unit3(np.asarray(direction, dtype=np.float64))
    u = toward_probe(fov, point_mm, d)
    w = np.array([d[1] * u[2] - d[2] * u[1], d[2] * u[0] - d[0] * u[2], d[0] * u[1] - d[1] * u[0]])  # d x u
    return u, w
