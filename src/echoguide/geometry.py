"""Rigid transforms, quaternions, line directions and instrument roll frames.

Pure numpy: no numba, no I/O, no state.

Conventions (see ``docs/ARCHITECTURE.md``):

- Points, directions and translations are ``(x, y, z)`` in millimetres.
- A rigid transform is a 4x4 float64 matrix named ``b_from_a``:
  ``p_b = b_from_a @ p_a`` for homogeneous column vectors.
- Quaternions are scalar first, ``(w, x, y, z)``, Hamilton convention,
  active rotations. ``q`` and ``-q`` are the same rotation.
- A line direction is a unit vector; lines are undirected (``d`` and ``-d``
  are the same line). Angles follow the thesis' Eq. 3.10:
  ``d = (cos t cos p, sin t cos p, sin p)``.

Most functions accept a batch of inputs with leading dimensions
(``(..., 4)`` quaternions, ``(..., 3, 3)`` rotations, ``(..., 3)`` vectors)
and broadcast them the numpy way.
"""

from __future__ import annotations

import functools
import logging

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "make_transform",
    "invert_transform",
    "compose",
    "apply_transform",
    "apply_rotation",
    "is_rigid",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
    "quaternion_multiply",
    "quaternion_conjugate",
    "axis_angle_to_rotation",
    "rotation_angle_rad",
    "quaternion_angle_rad",
    "average_quaternions",
    "direction_from_angles",
    "angles_from_direction",
    "line_angle_rad",
    "roll_reference",
    "frame_from_axis",
    "roll_from_frame",
]

#: Default tolerance for rigidity / orthonormality checks.
RIGID_TOL = 1e-6

#: A direction closer than this (``|d x z|``) to the z axis uses the x axis
#: as the roll reference instead of "toward the transducer".
_PARALLEL_TOL = 1e-6

#: Below this ``hypot(x, y)`` a unit line direction is treated as a pole of
#: the (theta, phi) parametrisation: theta = 0, phi = +pi/2.
_POLE_TOL = 1e-12

_TOWARD_TRANSDUCER = np.array([0.0, 0.0, -1.0])
_X_AXIS = np.array([1.0, 0.0, 0.0])
_TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------


def _format_shape(shape):
    return "(" + ", ".join(str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"


def _as_float_array(value, name, trailing, *, batch=True):
    """Convert ``value`` to float64 and check its trailing shape.

    Parameters
    ----------
    value : array_like
        Input.
    name : str
        Parameter name used in error messages.
    trailing : tuple of int
        Required trailing shape, e.g. ``(3, 3)``.
    batch : bool
        If True, any number of leading (batch) dimensions is allowed.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an array of real numbers, got {type(value).__name__}") from exc
    n = len(trailing)
    if batch:
        ok = arr.ndim >= n and arr.shape[arr.ndim - n:] == tuple(trailing)
    else:
        ok = arr.shape == tuple(trailing)
    if not ok:
        expected = _format_shape(trailing)
        if batch:
            expected += " or (..., " + ", ".join(str(t) for t in trailing) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    return arr


def _require_finite(arr, name):
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite values")


def _normalize(vectors, name):
    """Return ``vectors / |vectors|`` along the last axis; error on zero norm."""
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm)):
        raise ValueError(f"{name} must contain only finite values")
    if np.any(norm == 0.0):
        raise ValueError(f"{name} must have non-zero norm")
    return vectors / norm


def _scalar_or_array(arr):
    """Return a numpy scalar for 0-d results, the array otherwise."""
    return arr[()] if arr.ndim == 0 else arr


# --------------------------------------------------------------------------
# rigid transforms
# --------------------------------------------------------------------------


def _rotation_error(R):
    """Max deviation of ``R^T R`` from identity, and ``det(R)`` (batched)."""
    eye = np.eye(3)
    gram = np.swapaxes(R, -1, -2) @ R
    err = np.max(np.abs(gram - eye), axis=(-2, -1))
    return err, np.linalg.det(R)


def is_rigid(T, tol=RIGID_TOL):
    """Whether ``T`` is a proper rigid transform (rotation + translation).

    Parameters
    ----------
    T : (4, 4) or (..., 4, 4) array_like
        Homogeneous transform(s).
    tol : float, optional
        Absolute tolerance on ``R^T R - I``, on ``det(R) - 1`` and on the last
        row ``[0, 0, 0, 1]``.

    Returns
    -------
    bool or ndarray of bool
        True where the upper-left 3x3 block is orthonormal with det +1, the
        last row is ``[0, 0, 0, 1]`` and all entries are finite. A bool for a
        single (4, 4) input, an array of shape ``(...)`` for a batch.
    """
    T = _as_float_array(T, "T", (4, 4))
    finite = np.all(np.isfinite(T), axis=(-2, -1))
    safe = np.where(finite[..., None, None], T, np.eye(4))
    err, det = _rotation_error(safe[..., :3, :3])
    last_row_ok = np.all(np.abs(safe[..., 3, :] - [0.0, 0.0, 0.0, 1.0]) <= tol, axis=-1)
    ok = finite & (err <= tol) & (np.abs(det - 1.0) <= tol) & last_row_ok
    return bool(ok) if ok.ndim == 0 else ok


def _check_rotation(R, name, tol=RIGID_TOL):
    _require_finite(R, name)
    err, det = _rotation_error(R)
    worst = int(np.argmax(err)) if err.ndim else 0
    if np.any(err > tol):
        raise ValueError(
            f"{name} is not a rotation matrix: max |R^T R - I| = {np.max(err):.3g} "
            f"(tolerance {tol:g})" + (f" at batch index {worst}" if err.ndim else ""))
    if np.any(det <= 0):
        raise ValueError(f"{name} is not a proper rotation: det = {np.min(det):.6g} (must be +1)")


def _check_rigid(T, name, tol=RIGID_TOL):
    _require_finite(T, name)
    last = T[..., 3, :]
    if np.any(np.abs(last - [0.0, 0.0, 0.0, 1.0]) > tol):
        raise ValueError(f"{name} is not rigid: last row must be [0, 0, 0, 1]")
    _check_rotation(T[..., :3, :3], f"{name}[:3, :3]", tol)


def make_transform(rotation=None, translation_mm=None):
    """Build a 4x4 rigid transform from a rotation matrix and a translation.

    Parameters
    ----------
    rotation : (3, 3) array_like, optional
        Rotation matrix (orthonormal, det +1, tolerance 1e-6). Identity if
        omitted.
    translation_mm : (3,) array_like, optional
        Translation in mm (the image of the origin). Zero if omitted.

    Returns
    -------
    (4, 4) ndarray of float64
        ``b_from_a`` with ``p_b = rotation @ p_a + translation_mm``.
    """
    T = np.eye(4)
    if rotation is not None:
        R = _as_float_array(rotation, "rotation", (3, 3), batch=False)
        _check_rotation(R, "rotation")
        T[:3, :3] = R
    if translation_mm is not None:
        t = _as_float_array(translation_mm, "translation_mm", (3,), batch=False)
        _require_finite(t, "translation_mm")
        T[:3, 3] = t
    return T


def invert_transform(b_from_a):
    """Invert a rigid transform exactly: ``R^T`` and ``-R^T t``.

    Parameters
    ----------
    b_from_a : (4, 4) or (..., 4, 4) array_like
        Rigid transform(s) (validated with tolerance 1e-6).

    Returns
    -------
    (4, 4) or (..., 4, 4) ndarray of float64
        ``a_from_b``.

    Raises
    ------
    ValueError
        If the input is not a proper rigid transform. Invert general affine
        matrices (e.g. ``us_from_ijk``) with :func:`numpy.linalg.inv`.
    """
    T = _as_float_array(b_from_a, "b_from_a", (4, 4))
    _check_rigid(T, "b_from_a")
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms):
    """Compose homogeneous transforms left to right (matrix product).

    ``compose(c_from_b, b_from_a)`` is ``c_from_a``: names chain like the
    matrix product ``c_from_b @ b_from_a``.

    Parameters
    ----------
    *transforms : (4, 4) or (..., 4, 4) array_like
        One or more transforms (rigid or affine); batches broadcast.

    Returns
    -------
    (4, 4) or (..., 4, 4) ndarray of float64
    """
    if not transforms:
        raise ValueError("compose needs at least one transform")
    mats = [_as_float_array(T, f"transforms[{i}]", (4, 4)) for i, T in enumerate(transforms)]
    return functools.reduce(np.matmul, mats)


def apply_transform(b_from_a, points_a):
    """Map points from frame a to frame b.

    Parameters
    ----------
    b_from_a : (4, 4) or (..., 4, 4) array_like
        Homogeneous transform (rigid or affine, last row ``[0, 0, 0, 1]``).
    points_a : (3,) or (..., 3) array_like
        Points ``(x, y, z)`` in frame a (mm).

    Returns
    -------
    (..., 3) ndarray of float64
        Points in frame b (batch dimensions broadcast).
    """
    T = _as_float_array(b_from_a, "b_from_a", (4, 4))
    p = _as_float_array(points_a, "points_a", (3,))
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def apply_rotation(b_from_a, vectors):
    """Rotate direction vectors from frame a to frame b (no translation).

    Parameters
    ----------
    b_from_a : (4, 4) or (..., 4, 4) array_like
        Homogeneous transform; only its upper-left 3x3 block is used.
    vectors : (3,) or (..., 3) array_like
        Directions in frame a.

    Returns
    -------
    (..., 3) ndarray of float64
    """
    T = _as_float_array(b_from_a, "b_from_a", (4, 4))
    v = _as_float_array(vectors, "vectors", (3,))
    return np.einsum("...ij,...j->...i", T[..., :3, :3], v)


# --------------------------------------------------------------------------
# quaternions
# --------------------------------------------------------------------------


def rotation_to_quaternion(R):
    """Convert rotation matrices to unit quaternions (Shepperd's method).

    The quaternion convention is scalar first ``(w, x, y, z)``, Hamilton,
    active, matching the thesis' Eq. 4.12 (see
    :func:`quaternion_to_rotation`). The thesis' Eq. 4.7 has the opposite
    sign on the vector part (``q1 = (R23 - R32) / 4 q0``, i.e. it returns the
    conjugate); this function is the inverse of Eq. 4.12 instead, so
    ``quaternion_to_rotation(rotation_to_quaternion(R)) == R``.

    Shepperd's method divides by the largest of ``4w², 4x², 4y², 4z²`` (each
    at least 1 for the largest), so it is accurate for every rotation,
    including 180 degrees where ``w = 0``.

    Parameters
    ----------
    R : (3, 3) or (..., 3, 3) array_like
        Rotation matrices. Orthonormality is not checked; a slightly
        non-orthonormal input gives the quaternion of a nearby rotation.

    Returns
    -------
    (4,) or (..., 4) ndarray of float64
        Unit quaternions with ``w >= 0`` (when ``w == 0`` the first non-zero
        vector component is positive).
    """
    R = _as_float_array(R, "R", (3, 3))
    _require_finite(R, "R")
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4 * (w², x², y², z²)
    sq = np.stack([1.0 + r00 + r11 + r22,
                   1.0 + r00 - r11 - r22,
                   1.0 - r00 + r11 - r22,
                   1.0 - r00 - r11 + r22], axis=-1)
    d21 = R[..., 2, 1] - R[..., 1, 2]  # 4 w x
    d02 = R[..., 0, 2] - R[..., 2, 0]  # 4 w y
    d10 = R[..., 1, 0] - R[..., 0, 1]  # 4 w z
    s01 = R[..., 0, 1] + R[..., 1, 0]  # 4 x y
    s02 = R[..., 0, 2] + R[..., 2, 0]  # 4 x z
    s12 = R[..., 1, 2] + R[..., 2, 1]  # 4 y z
    # Row c is 4 * q_c * (w, x, y, z): pick the row with the largest q_c².
    candidates = np.stack([
        np.stack([sq[..., 0], d21, d02, d10], axis=-1),
        np.stack([d21, sq[..., 1], s01, s02], axis=-1),
        np.stack([d02, s01, sq[..., 2], s12], axis=-1),
        np.stack([d10, s02, s12, sq[..., 3]], axis=-1),
    ], axis=-2)
    pick = np.argmax(sq, axis=-1)
    q = np.take_along_axis(candidates, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return _canonical_sign(q)


def _canonical_sign(q):
    """Flip quaternions so that w > 0, or the first non-zero component is > 0."""
    nonzero = q != 0.0
    first = np.argmax(nonzero, axis=-1)
    lead = np.take_along_axis(q, first[..., None], axis=-1)
    return np.where(lead < 0.0, -q, q)


def quaternion_to_rotation(q):
    """Convert quaternions to rotation matrices (thesis Eq. 4.12).

    ``R = [[1-2(y²+z²), 2(xy-wz),   2(wy+xz)],
           [2(xy+wz),   1-2(x²+z²), 2(yz-wx)],
           [2(xz-wy),   2(wx+yz),   1-2(x²+y²)]]``

    This is the Hamilton, active convention; it is the exact inverse of
    :func:`rotation_to_quaternion` (not of the thesis' Eq. 4.7, which has
    the opposite sign on the vector part).

    Parameters
    ----------
    q : (4,) or (..., 4) array_like
        Quaternions ``(w, x, y, z)``; normalised before use.

    Returns
    -------
    (3, 3) or (..., 3, 3) ndarray of float64

    Raises
    ------
    ValueError
        If a quaternion has zero (or non-finite) norm.
    """
    q = _normalize(_as_float_array(q, "q", (4,)), "q")
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - w * z)
    R[..., 0, 2] = 2.0 * (w * y + x * z)
    R[..., 1, 0] = 2.0 * (x * y + w * z)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - w * x)
    R[..., 2, 0] = 2.0 * (x * z - w * y)
    R[..., 2, 1] = 2.0 * (w * x + y * z)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def quaternion_multiply(q1, q2):
    """Hamilton product ``q1 ⊗ q2``.

    With this convention ``quaternion_to_rotation(q1 ⊗ q2) ==
    quaternion_to_rotation(q1) @ quaternion_to_rotation(q2)``: ``q2`` is
    applied first.

    Parameters
    ----------
    q1, q2 : (4,) or (..., 4) array_like
        Quaternions ``(w, x, y, z)`` (not normalised); batches broadcast.

    Returns
    -------
    (..., 4) ndarray of float64
    """
    a = _as_float_array(q1, "q1", (4,))
    b = _as_float_array(q2, "q2", (4,))
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def quaternion_conjugate(q):
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation for unit ``q``.

    Parameters
    ----------
    q : (4,) or (..., 4) array_like

    Returns
    -------
    (..., 4) ndarray of float64
    """
    q = _as_float_array(q, "q", (4,))
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def axis_angle_to_rotation(axis, angle_rad):
    """Rotation matrix for a right-handed rotation of ``angle_rad`` about ``axis``.

    Parameters
    ----------
    axis : (3,) or (..., 3) array_like
        Rotation axis (normalised here; must be non-zero).
    angle_rad : float or array_like
        Rotation angle in radians; broadcasts with the batch shape of ``axis``.

    Returns
    -------
    (3, 3) or (..., 3, 3) ndarray of float64
    """
    n = _normalize(_as_float_array(axis, "axis", (3,)), "axis")
    try:
        half = 0.5 * np.asarray(angle_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("angle_rad must be a real number or an array of real numbers") from exc
    _require_finite(half, "angle_rad")
    half = half[..., None]
    vector = np.sin(half) * n
    scalar = np.broadcast_to(np.cos(half), vector.shape[:-1] + (1,))
    return quaternion_to_rotation(np.concatenate([scalar, vector], axis=-1))


def rotation_angle_rad(R_a, R_b):
    """Angle of the relative rotation ``R_a^T R_b``, in ``[0, pi]``.

    Computed as ``atan2(sin, cos)`` from the antisymmetric part and the trace
    of the relative rotation, which is accurate for tiny angles and near
    180 degrees (unlike ``acos((tr - 1) / 2)``).

    Parameters
    ----------
    R_a, R_b : (3, 3) or (..., 3, 3) array_like
        Rotation matrices; batches broadcast.

    Returns
    -------
    float or ndarray of float64
    """
    a = _as_float_array(R_a, "R_a", (3, 3))
    b = _as_float_array(R_b, "R_b", (3, 3))
    rel = np.swapaxes(a, -1, -2) @ b
    cos = 0.5 * (np.trace(rel, axis1=-2, axis2=-1) - 1.0)
    axial = np.stack([rel[..., 2, 1] - rel[..., 1, 2],
                      rel[..., 0, 2] - rel[..., 2, 0],
                      rel[..., 1, 0] - rel[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(axial, axis=-1)
    return _scalar_or_array(np.arctan2(sin, cos))


def quaternion_angle_rad(q1, q2):
    """Rotation angle between two quaternions, in ``[0, pi]`` (thesis Eq. 4.9).

    Mathematically ``2 acos(|q1 . q2| / (|q1| |q2|))`` (with the absolute
    value, so ``q`` and ``-q`` are the same rotation). Computed as
    ``2 atan2(|v|, |w|)`` of the relative quaternion ``conj(q1) ⊗ q2``,
    which stays accurate for tiny angles where ``acos`` loses half the
    digits.

    Parameters
    ----------
    q1, q2 : (4,) or (..., 4) array_like
        Quaternions ``(w, x, y, z)``, normalised here (non-zero norm).

    Returns
    -------
    float or ndarray of float64
    """
    a = _normalize(_as_float_array(q1, "q1", (4,)), "q1")
    b = _normalize(_as_float_array(q2, "q2", (4,)), "q2")
    rel = quaternion_multiply(quaternion_conjugate(a), b)
    angle = 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))
    return _scalar_or_array(angle)


def average_quaternions(qs, weights=None):
    """Sign-aligned, normalised (weighted) barycenter of quaternions (Eq. 4.11).

    Each quaternion is normalised, flipped if its dot product with the
    reference quaternion is negative (the first one, or the one with the
    largest weight), then the weighted sum is normalised. This is a good
    approximation of the mean rotation for spreads within ~40 degrees
    (Gramkow 2001).

    Parameters
    ----------
    qs : (n, 4) array_like
        Quaternions ``(w, x, y, z)``, n >= 1, each with non-zero norm.
    weights : (n,) array_like, optional
        Non-negative finite weights with a positive sum. Equal if omitted.

    Returns
    -------
    (4,) ndarray of float64
        Unit quaternion on the same hemisphere as the reference (not
        re-canonicalised to ``w >= 0``).

    Raises
    ------
    ValueError
        On empty input, bad shapes or weights, or if the aligned quaternions
        cancel out (zero-norm sum).
    """
    q = _as_float_array(qs, "qs", (4,))
    if q.ndim != 2:
        raise ValueError(f"qs must have shape (n, 4), got {q.shape}")
    n = q.shape[0]
    if n == 0:
        raise ValueError("qs must contain at least one quaternion")
    q = _normalize(q, "qs")
    if weights is None:
        w = np.ones(n)
        ref = 0
    else:
        w = _as_float_array(weights, "weights", (n,), batch=False)
        _require_finite(w, "weights")
        if np.any(w < 0) or not np.sum(w) > 0:
            raise ValueError("weights must be non-negative with a positive sum")
        ref = int(np.argmax(w))
    signs = np.where(q @ q[ref] < 0.0, -1.0, 1.0)
    total = np.sum((w * signs)[:, None] * q, axis=0)
    norm = np.linalg.norm(total)
    if not norm > 1e-12 * np.sum(w):
        raise ValueError("quaternions cancel out: their aligned weighted sum has zero norm")
    return total / norm


# --------------------------------------------------------------------------
# line directions (Eq. 3.10)
# --------------------------------------------------------------------------


def direction_from_angles(theta_rad, phi_rad):
    """Unit direction ``(cos t cos p, sin t cos p, sin p)`` (thesis Eq. 3.10).

    Parameters
    ----------
    theta_rad : float or array_like
        Azimuth in the x-y plane from +x toward +y, radians.
    phi_rad : float or array_like
        Elevation from the x-y plane toward +z, radians. Broadcasts with
        ``theta_rad``.

    Returns
    -------
    (..., 3) ndarray of float64
        Unit vectors in the us frame; the batch shape is the broadcast shape
        of the inputs.
    """
    try:
        t = np.asarray(theta_rad, dtype=np.float64)
        p = np.asarray(phi_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("theta_rad and phi_rad must be real numbers or arrays of real numbers") from exc
    try:
        t, p = np.broadcast_arrays(t, p)
    except ValueError as exc:
        raise ValueError(
            f"theta_rad and phi_rad must broadcast together, got shapes {t.shape} and {p.shape}") from exc
    cos_p = np.cos(p)
    return np.stack([np.cos(t) * cos_p, np.sin(t) * cos_p, np.sin(p)], axis=-1)


def angles_from_direction(direction):
    """Canonical ``(theta, phi)`` of an undirected line (inverse of Eq. 3.10).

    ``d`` and ``-d`` give the same pair: ``theta`` in ``[0, pi)``, ``phi`` in
    ``[-pi/2, pi/2]``. At the poles (``d`` within 1e-12 of +-z) the result is
    ``theta = 0, phi = +pi/2``. As for any chart of the undirected lines, the
    result jumps across ``theta = 0 / pi`` and at the poles.

    Parameters
    ----------
    direction : (3,) or (..., 3) array_like
        Line directions (normalised here; must be non-zero).

    Returns
    -------
    theta_rad, phi_rad : float or ndarray of float64
        Each of the batch shape ``(...)`` (numpy scalars for a single input).
    """
    d = _normalize(_as_float_array(direction, "direction", (3,)), "direction")
    x, y, z = np.moveaxis(d, -1, 0)
    rho = np.hypot(x, y)
    theta = np.arctan2(y, x)
    phi = np.arctan2(z, rho)
    flip = (theta < 0.0) | (theta >= np.pi)
    theta = np.where(flip, np.where(theta < 0.0, theta + np.pi, theta - np.pi), theta)
    phi = np.where(flip, -phi, phi)
    # theta + pi can round up to pi for tiny negative theta.
    theta = np.where(theta >= np.pi, 0.0, theta)
    pole = rho <= _POLE_TOL
    theta = np.where(pole, 0.0, theta)
    phi = np.where(pole, 0.5 * np.pi, phi)
    return _scalar_or_array(theta), _scalar_or_array(phi)


def line_angle_rad(d1, d2):
    """Angle between two undirected lines, in ``[0, pi/2]``.

    ``acos(|d1 . d2|)`` for unit vectors, computed as
    ``atan2(|d1 x d2|, |d1 . d2|)`` for accuracy at small angles.

    Parameters
    ----------
    d1, d2 : (3,) or (..., 3) array_like
        Directions (normalised here; non-zero); batches broadcast.

    Returns
    -------
    float or ndarray of float64
    """
    a = _normalize(_as_float_array(d1, "d1", (3,)), "d1")
    b = _normalize(_as_float_array(d2, "d2", (3,)), "d2")
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.abs(np.sum(a * b, axis=-1))
    return _scalar_or_array(np.arctan2(cross, dot))


# --------------------------------------------------------------------------
# instrument roll frame
# --------------------------------------------------------------------------


def roll_reference(direction):
    """Reference axes ``(e1, e2)`` perpendicular to an instrument direction.

    ``e1`` is the component of "toward the transducer" (us ``-z``,
    ``(0, 0, -1)``) perpendicular to ``direction``, normalised. When
    ``direction`` is within 1e-6 of parallel to z (``|d x z| < 1e-6``), the
    x axis ``(1, 0, 0)`` projected onto the perpendicular plane is used
    instead. ``e2 = direction x e1``, so ``(e1, e2, direction)`` is a
    right-handed orthonormal basis.

    Parameters
    ----------
    direction : (3,) or (..., 3) array_like
        Instrument axis in the us frame (normalised here; non-zero).

    Returns
    -------
    e1, e2 : (..., 3) ndarray of float64
    """
    d = _normalize(_as_float_array(direction, "direction", (3,)), "direction")
    parallel = np.hypot(d[..., 0], d[..., 1]) < _PARALLEL_TOL
    ref = np.where(parallel[..., None], _X_AXIS, _TOWARD_TRANSDUCER)
    e1 = ref - np.sum(ref * d, axis=-1, keepdims=True) * d
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(d, e1)
    return e1, e2


def frame_from_axis(origin_mm, direction, roll_rad=0.0):
    """Object frame of an axial instrument: ``us_from_obj``.

    The z column is ``direction``; the x column is
    ``cos(roll) e1 + sin(roll) e2`` with ``(e1, e2)`` from
    :func:`roll_reference`; the y column is ``z x x``; the translation is
    ``origin_mm``. The result is a proper rigid transform (det +1).

    Parameters
    ----------
    origin_mm : (3,) or (..., 3) array_like
        Frame origin (e.g. instrument tip) in the us frame, mm.
    direction : (3,) or (..., 3) array_like
        Instrument axis (normalised here; non-zero).
    roll_rad : float or array_like, optional
        Roll about the axis, radians, measured from ``e1`` toward ``e2``.

    Returns
    -------
    (4, 4) or (..., 4, 4) ndarray of float64
        ``us_from_obj``; batch dimensions broadcast.
    """
    o = _as_float_array(origin_mm, "origin_mm", (3,))
    _require_finite(o, "origin_mm")
    z = _normalize(_as_float_array(direction, "direction", (3,)), "direction")
    try:
        roll = np.asarray(roll_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("roll_rad must be a real number or an array of real numbers") from exc
    _require_finite(roll, "roll_rad")
    e1, e2 = roll_reference(z)
    roll = roll[..., None]
    x = np.cos(roll) * e1 + np.sin(roll) * e2
    x, z, o = np.broadcast_arrays(x, z, o)
    y = np.cross(z, x)
    T = np.zeros(x.shape[:-1] + (4, 4))
    T[..., :3, 0] = x
    T[..., :3, 1] = y
    T[..., :3, 2] = z
    T[..., :3, 3] = o
    T[..., 3, 3] = 1.0
    return T


def roll_from_frame(us_from_obj):
    """Roll angle of an object frame about its z axis (inverse of :func:`frame_from_axis`).

    Parameters
    ----------
    us_from_obj : (4, 4) or (..., 4, 4) array_like
        Rigid transform(s) whose z column is the instrument axis.

    Returns
    -------
    float or ndarray of float64
        Roll in ``[0, 2 pi)``: the angle of the x column from ``e1`` toward
        ``e2`` of :func:`roll_reference` of the z column.
    """
    T = _as_float_array(us_from_obj, "us_from_obj", (4, 4))
    _check_rigid(T, "us_from_obj")
    x = T[..., :3, 0]
    e1, e2 = roll_reference(T[..., :3, 2])
    roll = np.mod(np.arctan2(np.sum(x * e2, axis=-1), np.sum(x * e1, axis=-1)), _TWO_PI)
    roll = np.where(roll >= _TWO_PI, 0.0, roll)
    return _scalar_or_array(roll)
