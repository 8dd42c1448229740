"""Perspective pinhole camera in the ultrasound frame: rays per pixel and point projection.

Conventions
-----------
All positions are mm in the us frame (origin at the transducer face centre,
+z the beam / depth). Images are ``(height, width)`` arrays indexed
``[row, col]``, row 0 at the *top*; pixel ``(col, row)`` has its centre at
``(col + 0.5, row + 0.5)`` in continuous image coordinates, so
:func:`project` returns ``[col, row]`` such that a point on the ray through
the centre of pixel ``(c, r)`` projects to exactly ``(c, r)``.

The camera basis is ``forward = normalize(look_at - eye)``,
``right = normalize(forward x up)``, ``true_up = right x forward``; screen +x is
``right`` (increasing column), screen +y is ``true_up`` (decreasing row).
Depth is the Euclidean distance from the eye (the ray parameter of a unit
direction), the same quantity as :attr:`Rendering.first_hit_depth_mm`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["Camera", "rays", "project"]

#: Screen "up" of the default views: the probe face (us z = 0) at the top of the image.
US_UP = (0.0, 0.0, -1.0)


def _vec3(value, name):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a length-3 sequence of real numbers (x, y, z), "
                        f"got {type(value).__name__}") from exc
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (x, y, z in mm), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return tuple(float(x) for x in arr)


def _pos_int(value, name):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if int(value) <= 0:
        raise ValueError(f"{name} must be a positive number of pixels, got {int(value)}")
    return int(value)


def _real(value, name):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


@dataclasses.dataclass(frozen=True)
class Camera:
    """A perspective pinhole camera looking into the us frame.

    Parameters
    ----------
    eye_mm : (3,) array_like
        Eye (centre of projection) position, mm, us frame.
    look_at_mm : (3,) array_like
        Point the optical axis passes through (image centre), mm, us frame.
    up : (3,) array_like, optional
        Approximate screen-up direction (us frame, any length, not parallel to
        the viewing direction). Default ``(0, 0, -1)``: shallow depths (the
        probe face) at the top of the image.
    fov_y_deg : float, optional
        Vertical field of view in degrees, in (0, 179).
    width, height : int, optional
        Image size in pixels (default 640 x 480).

    Notes
    -----
    Stored as tuples of floats so the camera is hashable and immutable; use
    :attr:`forward`, :attr:`right`, :attr:`true_up` for the orthonormal basis.
    """

    eye_mm: tuple
    look_at_mm: tuple
    up: tuple = US_UP
    fov_y_deg: float = 30.0
    width: int = 640
    height: int = 480

    def __post_init__(self):
        eye = _vec3(self.eye_mm, "eye_mm")
        look = _vec3(self.look_at_mm, "look_at_mm")
        up = _vec3(self.up, "up")
        fov = _real(self.fov_y_deg, "fov_y_deg")
        if not 0.0 < fov < 179.0:
            raise ValueError(f"fov_y_deg must be in (0, 179) degrees, got {fov}")
        width = _pos_int(self.width, "width")
        height = _pos_int(self.height, "height")
        d = np.subtract(look, eye)
        dist = float(np.linalg.norm(d))
        if not dist > 0.0:
            raise ValueError("look_at_mm must differ from eye_mm")
        un = float(np.linalg.norm(up))
        if not un > 0.0:
            raise ValueError("up must be a non-zero vector")
        if np.linalg.norm(np.cross(d / dist, np.asarray(up) / un)) < 1e-6:
            raise ValueError(f"up {list(up)} is parallel to the viewing direction {list(d / dist)}")
        for name, value in (("eye_mm", eye), ("look_at_mm", look), ("up", up), ("fov_y_deg", fov),
                            ("width", width), ("height", height)):
            object.__setattr__(self, name, value)

    # --- basis -------------------------------------------------------------
    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction (eye -> look-at), shape (3,), us frame."""
        d = np.subtract(self.look_at_mm, self.eye_mm)
        return d / np.linalg.norm(d)

    @property
    def right(self) -> np.ndarray:
        """Unit screen-right direction (increasing column), shape (3,), us frame."""
        r = np.cross(self.forward, self.up)
        return r / np.linalg.norm(r)

    @property
    def true_up(self) -> np.ndarray:
        """Unit screen-up direction (decreasing row), orthogonal to forward, shape (3,)."""
        return np.cross(self.right, self.forward)

    @property
    def distance_mm(self) -> float:
        """Distance from the eye to the look-at point, mm."""
        return float(np.linalg.norm(np.subtract(self.look_at_mm, self.eye_mm)))

    @property
    def tan_half_fov(self) -> float:
        """``tan(fov_y / 2)``: half the image height at unit depth."""
        return math.tan(math.radians(self.fov_y_deg) / 2.0)

    def with_size(self, width: int, height: int) -> "Camera":
        """The same view at another image size (same vertical field of view)."""
        return dataclasses.replace(self, width=width, height=height)

    # --- constructors ------------------------------------------------------
    @classmethod
    def orbit(cls, volume_center, distance_mm, azimuth_deg=0.0, elevation_deg=0.0, *, width=640, height=480,
              fov_y_deg=30.0):
        """A camera on a sphere around ``volume_center``, looking at it, probe face up.

        Parameters
        ----------
        volume_center : (3,) array_like
            Look-at point, mm, us frame (e.g. ``volume.center_mm``).
        distance_mm : float
            Eye-to-centre distance (> 0).
        azimuth_deg : float
            Rotation of the eye about the us z axis. 0: the eye on the +y
            (elevation) side looking along -y, so +x (lateral) runs to the
            right of the image; positive values move the eye towards +x.
        elevation_deg : float
            Angle of the eye above the x-y plane towards the probe (-z),
            in (-90, 90): positive values look down from the probe side.
        width, height : int
            Image size, pixels.
        fov_y_deg : float
            Vertical field of view, degrees.

        Returns
        -------
        Camera
            ``eye = c + d (cos(el) (sin(az) x + cos(az) y) - sin(el) z)``, up ``-z``.
        """
        c = np.asarray(_vec3(volume_center, "volume_center"))
        dist = _real(distance_mm, "distance_mm")
        if not dist > 0.0:
            raise ValueError(f"distance_mm must be positive, got {dist}")
        az = math.radians(_real(azimuth_deg, "azimuth_deg"))
        el_deg = _real(elevation_deg, "elevation_deg")
        if not -90.0 < el_deg < 90.0:
            raise ValueError(f"elevation_deg must be in (-90, 90), got {el_deg}")
        el = math.radians(el_deg)
        direction = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), -math.sin(el)])
        return cls(tuple(c + dist * direction), tuple(c), US_UP, fov_y_deg, width, height)

    @classmethod
    def for_volume(cls, volume, *, azimuth_deg=20.0, elevation_deg=10.0, width=640, height=480, fov_y_deg=30.0,
                   margin=1.08):
        """The default view of a volume: an orbit camera just far enough to see the whole box.

        Parameters
        ----------
        volume : Volume
            The volume to frame; the camera looks at ``volume.center_mm``.
        azimuth_deg, elevation_deg : float
            Orbit angles (see :meth:`orbit`). Default 20 deg / 10 deg: the
            lateral-depth (x-z) plane seen slightly from the side and from
            the probe side, probe face at the top of the image.
        width, height, fov_y_deg :
            Image size in pixels and vertical field of view in degrees.
        margin : float
            Factor (>= 1) on the distance at which the 8 box corners exactly fit.

        Returns
        -------
        Camera
        """
        from echoguide.volume import Volume

        if not isinstance(volume, Volume):
            raise TypeError(f"volume must be an echoguide.Volume, got {type(volume).__name__}")
        margin = _real(margin, "margin")
        if margin < 1.0:
            raise ValueError(f"margin must be >= 1, got {margin}")
        probe = cls.orbit(volume.center_mm, 1.0, azimuth_deg, elevation_deg, width=width, height=height,
                          fov_y_deg=fov_y_deg)
        corners = _box_corners_mm(volume) - np.asarray(volume.center_mm)
        f, r, u = probe.forward, probe.right, probe.true_up
        tan_v = probe.tan_half_fov
        tan_h = tan_v * probe.width / probe.height
        along = corners @ f  # > 0: farther than the centre
        need = np.maximum(np.abs(corners @ r) / tan_h, np.abs(corners @ u) / tan_v) - along
        dist = margin * max(float(np.max(need)), float(np.max(-along)) + 1.0, 1.0)
        return cls.orbit(volume.center_mm, dist, azimuth_deg, elevation_deg, width=width, height=height,
                         fov_y_deg=fov_y_deg)


def _box_corners_mm(volume):
    """The 8 corners of the sampled box (outermost voxel centres), shape (8, 3), mm us frame."""
    nx, ny, nz = volume.shape_xyz
    ijk = np.array([[i, j, k] for i in (0, nx - 1) for j in (0, ny - 1) for k in (0, nz - 1)], dtype=np.float64)
    return volume.us_from_ijk_points(ijk)


def _check_camera(camera, name="camera"):
    if not isinstance(camera, Camera):
        raise TypeError(f"{name} must be an echoguide.render.Camera, got {type(camera).__name__}")
    return camera


def pixel_directions(camera, cols, rows):
    """Unit ray directions through continuous pixel positions; shapes broadcast, result (..., 3)."""
    t = camera.tan_half_fov
    half_h = camera.height / 2.0
    xn = (np.asarray(cols, dtype=np.float64) + 0.5 - camera.width / 2.0) / half_h * t
    yn = (half_h - (np.asarray(rows, dtype=np.float64) + 0.5)) / half_h * t
    d = camera.forward + xn[..., None] * camera.right + yn[..., None] * camera.true_up
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def rays(camera):
    """One ray per pixel centre.

    Parameters
    ----------
    camera : Camera

    Returns
    -------
    origins : ndarray, shape (height, width, 3), float64
        The eye position (mm, us frame), repeated (a broadcast, read-only view).
    directions : ndarray, shape (height, width, 3), float64
        Unit directions (us frame) through the pixel centres, row 0 at the top.
    """
    _check_camera(camera)
    rows, cols = np.meshgrid(np.arange(camera.height), np.arange(camera.width), indexing="ij")
    directions = pixel_directions(camera, cols, rows)
    origins = np.broadcast_to(np.asarray(camera.eye_mm), directions.shape)
    return origins, directions


def project(camera, points_mm):
    """Project points (mm, us frame) to image coordinates.

    Parameters
    ----------
    camera : Camera
    points_mm : array_like, shape (N, 3) or (3,)
        Points in the us frame, mm.

    Returns
    -------
    pixels : ndarray, shape (N, 2), float64
        ``[col, row]``; integer values are pixel centres (row 0 at the top).
        NaN for points at or behind the eye plane.
    depth_mm : ndarray, shape (N,), float64
        Euclidean distance from the eye (comparable with
        ``Rendering.first_hit_depth_mm``); NaN for points at or behind the eye plane.
    """
    _check_camera(camera)
    try:
        p = np.asarray(points_mm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError("points_mm must be an array of real numbers with shape (N, 3)") from exc
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3) or (3,), got {np.shape(points_mm)}")
    rel = p - np.asarray(camera.eye_mm)
    z = rel @ camera.forward
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (rel @ camera.right) / z
        y = (rel @ camera.true_up) / z
    half_h = camera.height / 2.0
    t = camera.tan_half_fov
    cols = x / t * half_h + camera.width / 2.0 - 0.5
    rows = half_h - y / t * half_h - 0.5
    depth = np.linalg.norm(rel, axis=1)
    bad = ~(z > 1e-9)
    pixels = np.stack([cols, rows], axis=1)
    pixels[bad] = np.nan
    depth[bad] = np.nan
    return pixels, depth
