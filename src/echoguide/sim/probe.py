"""Probe geometry: the voxel grid a simulated 3D ultrasound probe produces.

The ultrasound frame ("us") has its origin at the centre of the transducer
face, +z along the beam into the body (depth), +x lateral, +y elevation.
Voxel centres are laid out so that x and y are centred on 0 and the first
depth sample sits half a voxel below the face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ProbeGeometry", "THESIS_PROBE", "MODERN_PROBE", "probe_preset"]


@dataclass(frozen=True)
class ProbeGeometry:
    """Voxel grid and scan geometry of a 3D probe.

    Parameters
    ----------
    shape_xyz : tuple of int
        Number of voxels (nx, ny, nz) along lateral, elevation and depth.
    extent_mm : tuple of float
        Physical size (x, y, z) of the voxel grid in mm.
    pyramidal : bool
        If True, voxels outside the scanned pyramid (apex at the transducer
        centre, half-angles below) are set to 0, and beams are radial from
        the apex. If False the beams are parallel to +z (a scan-converted
        box, as the thesis' SONOS 7500 volumes are stored).
    half_angle_x_deg, half_angle_y_deg : float
        Half-opening angles of the pyramid (lateral, elevation), degrees.
    rate_hz : float
        Volume rate of the probe.
    """

    shape_xyz: tuple[int, int, int] = (128, 48, 204)
    extent_mm: tuple[float, float, float] = (70.0, 30.0, 80.0)
    pyramidal: bool = False
    half_angle_x_deg: float = 30.0
    half_angle_y_deg: float = 15.0
    rate_hz: float = 25.0

    def __post_init__(self) -> None:
        shape = tuple(int(n) for n in self.shape_xyz)
        if len(shape) != 3 or min(shape) < 2:
            raise ValueError(f"shape_xyz must be 3 ints >= 2, got {self.shape_xyz!r}")
        if max(shape) > 2048 or math.prod(shape) > 2**28:
            raise ValueError(f"shape_xyz {shape} is too large (max 2048 per axis, 2**28 voxels)")
        extent = tuple(float(e) for e in self.extent_mm)
        if len(extent) != 3 or not all(math.isfinite(e) and e > 0 for e in extent):
            raise ValueError(f"extent_mm must be 3 positive finite numbers, got {self.extent_mm!r}")
        for name in ("half_angle_x_deg", "half_angle_y_deg"):
            a = float(getattr(self, name))
            if not 0 < a < 89:
                raise ValueError(f"{name} must be in (0, 89) degrees, got {a}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        object.__setattr__(self, "shape_xyz", shape)
        object.__setattr__(self, "extent_mm", extent)

    @property
    def shape_zyx(self) -> tuple[int, int, int]:
        """Voxel array shape (nz, ny, nx)."""
        nx, ny, nz = self.shape_xyz
        return (nz, ny, nx)

    @property
    def spacing_mm(self) -> np.ndarray:
        """Voxel spacing (sx, sy, sz) in mm, shape (3,)."""
        return np.asarray(self.extent_mm) / np.asarray(self.shape_xyz)

    @property
    def origin_mm(self) -> np.ndarray:
        """Centre of voxel (0, 0, 0) in the us frame, shape (3,)."""
        s = self.spacing_mm
        ex, ey, _ = self.extent_mm
        return np.array([-ex / 2 + s[0] / 2, -ey / 2 + s[1] / 2, s[2] / 2])

    @property
    def us_from_ijk(self) -> np.ndarray:
        """Affine (4, 4) from voxel index (i, j, k, 1) to us-frame mm."""
        m = np.eye(4)
        m[:3, :3] = np.diag(self.spacing_mm)
        m[:3, 3] = self.origin_mm
        return m

    @property
    def n_voxels(self) -> int:
        return math.prod(self.shape_xyz)

    def axes_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x (nx,), y (ny,), z (nz,) in mm."""
        o, s = self.origin_mm, self.spacing_mm
        return tuple(o[a] + s[a] * np.arange(self.shape_xyz[a]) for a in range(3))

    @property
    def field_of_view(self):
        """:class:`~echoguide.volume.FieldOfView` of this probe's volumes (parallel beams, or the pyramid)."""
        from echoguide.volume import FieldOfView

        if not self.pyramidal:
            return FieldOfView("linear")
        return FieldOfView("sector", (0.0, 0.0, 0.0), (self.half_angle_x_deg, self.half_angle_y_deg))

    def fov_mask(self) -> np.ndarray:
        """Boolean (nz, ny, nx): True inside the scanned field of view."""
        nz, ny, nx = self.shape_zyx
        if not self.pyramidal:
            return np.ones((nz, ny, nx), dtype=bool)
        x, y, z = self.axes_mm()
        tx = math.tan(math.radians(self.half_angle_x_deg))
        ty = math.tan(math.radians(self.half_angle_y_deg))
        zz = z[:, None, None]
        return (np.abs(x)[None, None, :] <= tx * zz) & (np.abs(y)[None, :, None] <= ty * zz)


THESIS_PROBE = ProbeGeometry()
"""The thesis' Philips SONOS 7500: 128 x 48 x 204 voxels over 7 x 3 x 8 cm at 25 Hz."""

MODERN_PROBE = ProbeGeometry(
    shape_xyz=(256, 256, 256),
    extent_mm=(90.0, 90.0, 120.0),
    pyramidal=True,
    half_angle_x_deg=40.0,
    half_angle_y_deg=40.0,
    rate_hz=25.0,
)
"""A modern matrix-array probe: 256^3 voxels over 9 x 9 x 12 cm, 80 x 80 degree pyramid."""

_PRESETS = {"thesis": THESIS_PROBE, "modern": MODERN_PROBE}


def probe_preset(name: str) -> ProbeGeometry:
    """Return a named probe preset: ``"thesis"`` or ``"modern"``."""
    try:
        return _PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown probe preset {name!r}; choose from {sorted(_PRESETS)}") from None
