"""The Volume: a voxel array, its geometry in the ultrasound frame, and a timestamp.

A :class:`Volume` is the one data type passed between pipeline stages. It is
immutable: the voxel array is stored as a read-only view and the geometry as
a read-only copy.

Conventions (see ``docs/ARCHITECTURE.md``): the voxel array has shape
``(nz, ny, nx)`` and is indexed ``[k, j, i]`` (``i`` fastest in memory);
``us_from_ijk`` maps the homogeneous voxel index column ``(i, j, k, 1)`` to
millimetres in the ultrasound ("us") frame, whose origin is the centre of the
transducer face, +z along the beam (depth), +x lateral, +y elevation. Voxel
indices refer to voxel centres.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import numbers

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["Volume", "FieldOfView", "SUPPORTED_DTYPES"]

#: Voxel dtypes a Volume accepts (native byte order).
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.int16), np.dtype(np.float32))

#: Relative tolerance for the orthogonality of the affine's columns.
_ORTHO_TOL = 1e-6


def _readonly(arr):
    view = arr.view()
    view.flags.writeable = False
    return view


def _supported_dtype_names():
    return ", ".join(str(dt) for dt in SUPPORTED_DTYPES)


def _validate_voxels(voxels):
    """Return a C-contiguous read-only view of ``voxels`` after validation."""
    if not isinstance(voxels, np.ndarray):
        raise TypeError(f"voxels must be a numpy.ndarray, got {type(voxels).__name__}")
    if voxels.ndim != 3:
        raise ValueError(f"voxels must be 3-D with shape (nz, ny, nx), got shape {voxels.shape}")
    if voxels.size == 0:
        raise ValueError(f"voxels must not be empty, got shape {voxels.shape}")
    dtype = voxels.dtype
    if dtype.type not in {dt.type for dt in SUPPORTED_DTYPES}:
        raise ValueError(f"voxels: dtype {dtype} is not supported; allowed dtypes are {_supported_dtype_names()}")
    if not dtype.isnative:
        raise ValueError(
            f"voxels: dtype {dtype.str} is not in native byte order; "
            "convert with voxels.astype(voxels.dtype.newbyteorder('='))")
    if dtype.kind == "f" and not np.all(np.isfinite(voxels)):
        raise ValueError("voxels: float voxels must all be finite (found NaN or inf)")
    if not voxels.flags.c_contiguous:
        voxels = np.ascontiguousarray(voxels)
    return _readonly(voxels)


def _validate_affine(us_from_ijk):
    """Return a read-only float64 copy of a valid ``us_from_ijk``."""
    try:
        A = np.array(us_from_ijk, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"us_from_ijk must be a 4x4 array of real numbers, got {type(us_from_ijk).__name__}") from exc
    if A.shape != (4, 4):
        raise ValueError(f"us_from_ijk must have shape (4, 4), got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError("us_from_ijk must contain only finite values")
    if not np.array_equal(A[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"us_from_ijk: last row must be [0, 0, 0, 1], got {A[3].tolist()}")
    _check_scaled_rotation(A[:3, :3])
    return _readonly(A)


def _check_scaled_rotation(M):
    """Check that ``M`` is a rotation times a positive diagonal scaling."""
    norms = np.linalg.norm(M, axis=0)
    for c in range(3):
        if not norms[c] > 0.0:
            raise ValueError(f"us_from_ijk: column {c} has zero length (voxel spacing must be positive)")
    for a, b in ((0, 1), (0, 2), (1, 2)):
        cos = float(M[:, a] @ M[:, b] / (norms[a] * norms[b]))
        if abs(cos) > _ORTHO_TOL:
            raise ValueError(f"us_from_ijk: columns {a} and {b} are not orthogonal (cos = {cos:.3g})")
    det = float(np.linalg.det(M / norms))
    if not det > 0.0:
        raise ValueError(
            f"us_from_ijk: the voxel axes are left-handed (det of the direction matrix = {det:.3g}); "
            "flip an axis of the voxel array instead")


def _validate_timestamp(timestamp_s):
    if isinstance(timestamp_s, bool) or not isinstance(timestamp_s, numbers.Real):
        raise TypeError(f"timestamp_s must be a real number, got {type(timestamp_s).__name__}")
    value = float(timestamp_s)
    if not np.isfinite(value):
        raise ValueError(f"timestamp_s must be finite, got {value}")
    return value


def _validate_frame_index(frame_index):
    if isinstance(frame_index, (bool, np.bool_)) or not isinstance(frame_index, numbers.Integral):
        raise TypeError(f"frame_index must be an int, got {type(frame_index).__name__}")
    value = int(frame_index)
    if value < 0:
        raise ValueError(f"frame_index must be non-negative, got {value}")
    return value


def _as_points(points, name):
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an array of real numbers") from exc
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (..., 3), got {arr.shape}")
    return arr


@dataclasses.dataclass(frozen=True)
class FieldOfView:
    """Where a volume's beams come from and which of its voxels they image (us frame, mm).

    Parameters
    ----------
    kind : {"linear", "sector"}
        ``"linear"``: parallel beams along +z; every voxel of the box is
        imaged (a linear array, or a scan-converted box as the thesis'
        SONOS 7500 volumes are stored). ``"sector"``: beams diverge from
        ``apex_mm`` (a phased matrix array steers every beam from its
        centre).
    apex_mm : (3,) tuple of float, optional
        Origin of the beams for ``"sector"`` (default: the us origin, the
        centre of the transducer face).
    half_angles_deg : (2,) tuple of float or None, optional
        For ``"sector"``: half-opening angles (lateral in the x-z plane,
        elevation in the y-z plane), degrees in (0, 90). Only the pyramid
        ``|x - ax| <= (z - az) tan(lateral)``, ``|y - ay| <= (z - az) tan(elevation)``
        is imaged; voxels outside it carry no echo. None: the whole box is
        imaged.

    A :class:`Volume` whose source does not know its field of view has
    ``field_of_view=None``; the trackers then infer one from the data
    (:func:`echoguide.track.field.infer_field_of_view`: a sector where the
    echoes fill only a pyramid, parallel beams where they fill the box).
    """

    kind: str = "sector"
    apex_mm: tuple = (0.0, 0.0, 0.0)
    half_angles_deg: tuple | None = None

    def __post_init__(self):
        if self.kind not in ("linear", "sector"):
            raise ValueError(f"field_of_view kind must be 'linear' or 'sector', got {self.kind!r}")
        apex = tuple(float(v) for v in np.asarray(self.apex_mm, dtype=np.float64).ravel())
        if len(apex) != 3 or not all(np.isfinite(apex)):
            raise ValueError(f"apex_mm must be 3 finite numbers, got {self.apex_mm!r}")
        object.__setattr__(self, "apex_mm", apex)
        if self.half_angles_deg is not None:
            angles = tuple(float(a) for a in self.half_angles_deg)
            if len(angles) != 2 or not all(0.0 < a < 90.0 for a in angles):
                raise ValueError(f"half_angles_deg must be (lateral, elevation) in (0, 90), got {self.half_angles_deg!r}")
            if self.kind == "linear":
                raise ValueError("half_angles_deg applies to a 'sector' field of view only")
            object.__setattr__(self, "half_angles_deg", angles)

    def beam_directions(self, points_mm):
        """Unit beam directions (away from the probe) at ``points_mm`` (..., 3): +z, or from the apex."""
        p = _as_points(points_mm, "points_mm")
        if self.kind == "linear":
            return np.broadcast_to(np.array([0.0, 0.0, 1.0]), p.shape).copy()
        v = p - np.asarray(self.apex_mm)
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 1e-9, v / np.where(n > 1e-9, n, 1.0), np.array([0.0, 0.0, 1.0]))

    def contains(self, points_mm):
        """Bool (...,): the points lie inside the imaged region (always True without half angles)."""
        p = _as_points(points_mm, "points_mm")
        if self.half_angles_deg is None:
            return np.ones(p.shape[:-1], dtype=bool)
        v = p - np.asarray(self.apex_mm)
        tx, ty = (np.tan(np.radians(a)) for a in self.half_angles_deg)
        return (v[..., 2] > 0) & (np.abs(v[..., 0]) <= v[..., 2] * tx) & (np.abs(v[..., 1]) <= v[..., 2] * ty)

    def to_dict(self) -> dict:
        out = {"kind": self.kind}
        if self.kind == "sector":
            out["apex_mm"] = list(self.apex_mm)
            out["half_angles_deg"] = None if self.half_angles_deg is None else list(self.half_angles_deg)
        return out

    @classmethod
    def from_dict(cls, obj) -> "FieldOfView":
        """Inverse of :meth:`to_dict`; raises ValueError on a malformed object."""
        if not isinstance(obj, dict) or obj.get("kind") not in ("linear", "sector"):
            raise ValueError(f"field of view must be {{'kind': 'linear' | 'sector', ...}}, got {obj!r}")
        if obj["kind"] == "linear":
            return cls("linear")
        return cls("sector", tuple(obj.get("apex_mm", (0.0, 0.0, 0.0))), obj.get("half_angles_deg"))


LINEAR = FieldOfView("linear")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Volume:
    """A 3D ultrasound volume: voxels, geometry and acquisition time.

    Parameters
    ----------
    voxels : ndarray, shape (nz, ny, nx)
        Voxel values indexed ``[k, j, i]``. dtype uint8 (native ultrasound),
        uint16, int16 or float32 (finite), native byte order. Stored as a
        C-contiguous read-only *view*: the caller's array is not copied
        (unless it is not C-contiguous) and is left writable, so do not
        modify it afterwards if you need the Volume to stay unchanged.
    us_from_ijk : (4, 4) array_like
        Affine mapping the voxel index column ``(i, j, k, 1)`` to mm in the
        us frame. Its upper 3x3 block must be a rotation times a positive
        diagonal scaling (orthogonal columns, positive lengths, det > 0);
        the last row must be exactly ``[0, 0, 0, 1]``. Stored as a read-only
        float64 copy.
    timestamp_s : float, optional
        Acquisition time in seconds (finite).
    frame_index : int, optional
        Non-negative sequence number of the frame.
    field_of_view : FieldOfView or None, optional
        Where the beams come from and which voxels they image, where the
        source knows it (None: unknown; the trackers infer it).

    Raises
    ------
    TypeError, ValueError
        On invalid input; the message names the parameter and the problem.
    """

    voxels: np.ndarray
    us_from_ijk: np.ndarray
    timestamp_s: float = 0.0
    frame_index: int = 0
    field_of_view: FieldOfView | None = None

    def __post_init__(self):
        if self.field_of_view is not None and not isinstance(self.field_of_view, FieldOfView):
            raise TypeError(f"field_of_view must be a FieldOfView or None, got {type(self.field_of_view).__name__}")
        object.__setattr__(self, "voxels", _validate_voxels(self.voxels))
        object.__setattr__(self, "us_from_ijk", _validate_affine(self.us_from_ijk))
        object.__setattr__(self, "timestamp_s", _validate_timestamp(self.timestamp_s))
        object.__setattr__(self, "frame_index", _validate_frame_index(self.frame_index))

    def __reduce__(self):
        # Re-run validation on unpickling so the arrays are read-only again.
        return (type(self), (np.asarray(self.voxels), self.us_from_ijk, self.timestamp_s, self.frame_index,
                             self.field_of_view))

    def __repr__(self):
        sx, sy, sz = self.spacing_mm
        return (f"Volume(shape_xyz={self.shape_xyz}, dtype={self.voxels.dtype}, "
                f"spacing_mm=({sx:.4g}, {sy:.4g}, {sz:.4g}), "
                f"timestamp_s={self.timestamp_s!r}, frame_index={self.frame_index})")

    # ------------------------------------------------------------------
    # construction helpers
    # ------------------------------------------------------------------

    @classmethod
    def from_spacing(cls, voxels, spacing_mm, origin_mm=None, *, timestamp_s=0.0, frame_index=0,
                     field_of_view=None):
        """Build an axis-aligned Volume from voxel spacing and origin.

        Parameters
        ----------
        voxels : ndarray, shape (nz, ny, nx)
            See :class:`Volume`.
        spacing_mm : (3,) array_like
            Voxel spacing ``(sx, sy, sz)`` in mm, all positive.
        origin_mm : (3,) array_like, optional
            Position in the us frame of the centre of voxel ``(0, 0, 0)``.
            Default: voxel centres centred laterally, ``x`` and ``y`` in
            ``[-(n-1) s / 2, (n-1) s / 2]``, and the first slice at
            ``z = sz / 2`` so the transducer face (the near boundary of the
            first voxel slice) lies at ``z = 0``.
        timestamp_s : float, optional
        frame_index : int, optional
        field_of_view : FieldOfView, optional

        Returns
        -------
        Volume
        """
        spacing = _as_points(spacing_mm, "spacing_mm")
        if spacing.shape != (3,):
            raise ValueError(f"spacing_mm must have shape (3,), got {spacing.shape}")
        if not (np.all(np.isfinite(spacing)) and np.all(spacing > 0)):
            raise ValueError(f"spacing_mm must be finite and positive, got {spacing.tolist()}")
        if origin_mm is None:
            if not isinstance(voxels, np.ndarray) or voxels.ndim != 3:
                # Let the Volume validation produce the precise error.
                origin = np.zeros(3)
            else:
                nz, ny, nx = voxels.shape
                origin = np.array([-0.5 * (nx - 1) * spacing[0], -0.5 * (ny - 1) * spacing[1], 0.5 * spacing[2]])
        else:
            origin = _as_points(origin_mm, "origin_mm")
            if origin.shape != (3,):
                raise ValueError(f"origin_mm must have shape (3,), got {origin.shape}")
        affine = np.eye(4)
        affine[:3, :3] = np.diag(spacing)
        affine[:3, 3] = origin
        return cls(voxels, affine, timestamp_s=timestamp_s, frame_index=frame_index, field_of_view=field_of_view)

    def with_voxels(self, new_voxels, *, timestamp_s=None, frame_index=None):
        """A new Volume with the same geometry and new voxel values.

        Parameters
        ----------
        new_voxels : ndarray, shape (nz, ny, nx)
            Same shape as :attr:`voxels`; any supported dtype.
        timestamp_s : float, optional
            Defaults to this volume's timestamp.
        frame_index : int, optional
            Defaults to this volume's frame index.

        Returns
        -------
        Volume
        """
        if isinstance(new_voxels, np.ndarray) and new_voxels.shape != self.voxels.shape:
            raise ValueError(f"new_voxels must have shape {self.voxels.shape} (same geometry), got {new_voxels.shape}")
        return Volume(
            new_voxels,
            self.us_from_ijk,
            timestamp_s=self.timestamp_s if timestamp_s is None else timestamp_s,
            frame_index=self.frame_index if frame_index is None else frame_index,
            field_of_view=self.field_of_view,
        )

    # ------------------------------------------------------------------
    # derived geometry
    # ------------------------------------------------------------------

    @property
    def shape_xyz(self):
        """tuple of int: ``(nx, ny, nz)``."""
        nz, ny, nx = self.voxels.shape
        return (nx, ny, nz)

    @functools.cached_property
    def spacing_mm(self):
        """(3,) ndarray: voxel spacing ``(sx, sy, sz)`` in mm (column norms)."""
        return _readonly(np.linalg.norm(self.us_from_ijk[:3, :3], axis=0))

    @property
    def origin_mm(self):
        """(3,) ndarray: us position (mm) of the centre of voxel ``(0, 0, 0)``."""
        return self.us_from_ijk[:3, 3]

    @functools.cached_property
    def direction(self):
        """(3, 3) ndarray: unit columns, the us directions of the i, j, k axes."""
        return _readonly(self.us_from_ijk[:3, :3] / self.spacing_mm)

    @functools.cached_property
    def ijk_from_us(self):
        """(4, 4) ndarray: inverse of :attr:`us_from_ijk` (mm to voxel index)."""
        inv = np.linalg.inv(self.us_from_ijk)
        inv[3] = [0.0, 0.0, 0.0, 1.0]
        return _readonly(inv)

    @functools.cached_property
    def extent_mm(self):
        """(3,) ndarray: physical size ``spacing * (nx, ny, nz)`` in mm."""
        return _readonly(self.spacing_mm * np.array(self.shape_xyz, dtype=np.float64))

    @functools.cached_property
    def center_mm(self):
        """(3,) ndarray: us position (mm) of the centre of the voxel grid."""
        centre_ijk = 0.5 * (np.array(self.shape_xyz, dtype=np.float64) - 1.0)
        return _readonly(self.us_from_ijk_points(centre_ijk))

    # ------------------------------------------------------------------
    # coordinate conversion
    # ------------------------------------------------------------------

    def us_from_ijk_points(self, ijk):
        """Map voxel indices to us coordinates.

        Parameters
        ----------
        ijk : (3,) or (..., 3) array_like
            Continuous voxel indices ``(i, j, k)``.

        Returns
        -------
        (..., 3) ndarray of float64
            Points ``(x, y, z)`` in mm, us frame.
        """
        p = _as_points(ijk, "ijk")
        A = self.us_from_ijk
        return p @ A[:3, :3].T + A[:3, 3]

    def ijk_from_us_points(self, xyz):
        """Map us coordinates to continuous voxel indices.

        Parameters
        ----------
        xyz : (3,) or (..., 3) array_like
            Points ``(x, y, z)`` in mm, us frame.

        Returns
        -------
        (..., 3) ndarray of float64
            Continuous voxel indices ``(i, j, k)`` (voxel centres at integers).
        """
        p = _as_points(xyz, "xyz")
        B = self.ijk_from_us
        return p @ B[:3, :3].T + B[:3, 3]
