"""The ultrasound simulator: turns a scene description at one instant into a Volume.

A :class:`SceneFrame` lists what is in the field at time t: tissue
primitives (speckle-textured shells, tori, boxes, half-spaces), an optional
instrument at a pose, an optional X target, and the blood echogenicity.
:class:`Simulator` renders it with the kernels of ``_kernels.py`` (numba) or
``_reference.py`` (plain numpy, for agreement tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from echoguide.sim import _kernels, _reference
from echoguide.sim.acoustics import Acoustics, depth_gains, speckle_field
from echoguide.sim.objects import MATERIALS, Instrument, InstrumentPlacement, XTarget
from echoguide.sim.probe import ProbeGeometry
from echoguide.volume import Volume

__all__ = ["TissuePrimitive", "SceneFrame", "Simulator", "BACKENDS"]

BACKENDS = ("numba", "numpy")
_KINDS = {"shell": 0, "torus": 1, "box": 2, "halfspace": 3, "ellipsoid": 4}


@dataclass(frozen=True)
class TissuePrimitive:
    """A speckle-textured tissue region.

    Parameters
    ----------
    kind : {"shell", "ellipsoid", "torus", "box", "halfspace"}
        ``shell``: ellipsoidal wall, ``size_mm`` = semi-axes, ``thickness_mm`` = wall;
        ``ellipsoid``: solid, ``size_mm`` = semi-axes;
        ``torus``: ring in the local xy-plane, ``size_mm[0]`` major and ``[1]`` minor radius;
        ``box``: half sizes ``size_mm``; ``halfspace``: everything with local z > 0.
    center_mm : (3,) position of the local origin in the us frame.
    rotation : (3, 3) ``us_from_local`` rotation (columns are the local axes).
    echogenicity : float, echo amplitude relative to a perfect specular reflector.
    edge_mm : float, width of the soft boundary.
    material_scale : (3,) local coordinates are multiplied by this before the speckle
        look-up, so a shrinking wall keeps its speckle attached to the tissue.
    anchor_mm : (3,) where the local origin sits in speckle-field space (defaults to
        the centre: a primitive at rest samples the field at its own voxels, so the
        field's depth-dependent PSF matches its depth).
    field_offset : (3,) extra (i, j, k) index offset into the speckle field, to
        decorrelate primitives that would otherwise share speckle.
    clip_z_mm : float
        Only the part with local z below this counts (e.g. the open base of a ventricle).
    """

    kind: str
    center_mm: np.ndarray
    size_mm: tuple[float, float, float]
    echogenicity: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    thickness_mm: float = 0.0
    edge_mm: float = 1.0
    material_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    anchor_mm: np.ndarray | None = None
    field_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    clip_z_mm: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"kind must be one of {sorted(_KINDS)}, got {self.kind!r}")
        c = np.asarray(self.center_mm, dtype=float).reshape(-1)
        r = np.asarray(self.rotation, dtype=float)
        if c.shape != (3,) or r.shape != (3, 3):
            raise ValueError("center_mm must be (3,) and rotation (3, 3)")
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6):
            raise ValueError("rotation must be orthonormal")
        if not (self.edge_mm > 0 and self.echogenicity >= 0):
            raise ValueError("edge_mm must be > 0 and echogenicity >= 0")
        if self.kind != "halfspace" and min(self.size_mm[:2 if self.kind == "torus" else 3]) <= 0:
            raise ValueError(f"size_mm must be positive, got {self.size_mm}")
        object.__setattr__(self, "center_mm", c)
        object.__setattr__(self, "rotation", r)
        a = c if self.anchor_mm is None else np.asarray(self.anchor_mm, dtype=float).reshape(3)
        object.__setattr__(self, "anchor_mm", a)

    def pack(self) -> np.ndarray:
        """Row of the kernels' primitive table (layout in ``_kernels.PRIM_LEN``)."""
        row = np.zeros(_kernels.PRIM_LEN)
        row[0] = _KINDS[self.kind]
        row[1:4] = self.center_mm
        row[4:13] = self.rotation.T.reshape(-1)  # local_from_us
        row[13:16] = self.size_mm
        row[16] = self.thickness_mm
        row[17] = self.echogenicity
        row[18] = self.edge_mm
        row[19:22] = self.material_scale
        row[22:25] = self.anchor_mm
        row[25:28] = self.field_offset
        row[28] = self.clip_z_mm if math.isfinite(self.clip_z_mm) else 1e30
        return row

    def bounding_radius_mm(self) -> float:
        """Radius of a sphere around ``center_mm`` containing the primitive (inf for a half-space)."""
        a, b, c = self.size_mm
        pad = 2.0 * self.edge_mm
        if self.kind in ("shell", "ellipsoid"):
            return max(a, b, c) + self.thickness_mm / 2 + pad
        if self.kind == "torus":
            return a + b + pad
        if self.kind == "box":
            return math.sqrt(a * a + b * b + c * c) + pad
        return math.inf


@dataclass(frozen=True)
class SceneFrame:
    """Everything in the scanned field at one instant."""

    tissue: tuple[TissuePrimitive, ...] = ()
    blood_echogenicity: float = 0.0
    instrument: Instrument | None = None
    instrument_pose: InstrumentPlacement | None = None
    target: XTarget | None = None

    def __post_init__(self) -> None:
        if (self.instrument is None) != (self.instrument_pose is None):
            raise ValueError("instrument and instrument_pose must be given together")


class Simulator:
    """Renders :class:`SceneFrame` objects into uint8 :class:`~echoguide.Volume` objects.

    Parameters
    ----------
    probe : ProbeGeometry
    acoustics : Acoustics
    seed : int
        Seeds the speckle field and the per-frame noise: the same seed and
        frame index give the same volume.
    backend : {"numba", "numpy"}
    """

    def __init__(self, probe: ProbeGeometry, acoustics: Acoustics | None = None, *, seed: int = 0,
                 backend: str = "numba") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if not isinstance(probe, ProbeGeometry):
            raise TypeError(f"probe must be a ProbeGeometry, got {type(probe).__name__}")
        self.probe = probe
        self.acoustics = acoustics if acoustics is not None else Acoustics()
        self.seed = int(seed)
        self.backend = backend
        self.field = speckle_field(probe, self.acoustics, np.random.default_rng([self.seed, 0xF1E1D]))
        self.attenuation, self.tgc = depth_gains(probe, self.acoustics)
        depth = probe.axes_mm()[2]
        sig = self.acoustics.psf_sigma_mm(depth)
        self.sigma_axial_mm = float(sig.axial_mm[0])
        self.sigma_lateral_mm = sig.lateral_mm.astype(np.float64)
        self.sigma_elevation_mm = sig.elevation_mm.astype(np.float64)
        self.lut = _grey_lut(self.acoustics)
        self._fov = probe.fov_mask() if probe.pyramidal else np.ones((1, 1, 1), dtype=bool)
        self._origin = probe.origin_mm.astype(np.float64)
        self._spacing = probe.spacing_mm.astype(np.float64)

    # -- pieces -------------------------------------------------------------------------
    def empty_echo(self) -> np.ndarray:
        return np.zeros(self.probe.shape_zyx, dtype=np.complex64)

    def add_tissue(self, echo: np.ndarray, tissue: tuple[TissuePrimitive, ...]) -> None:
        """Accumulate the speckle echo of tissue primitives into ``echo`` (in place)."""
        if not tissue:
            return
        prims = np.stack([t.pack() for t in tissue])
        boxes = np.stack([self._box_around(t.center_mm, t.bounding_radius_mm()) for t in tissue])
        if self.backend == "numba":
            _kernels.tissue_pass(echo, prims, boxes, self.field, self._origin, self._spacing)
        else:
            _reference.tissue_pass(echo, prims, boxes, self.field, self._origin, self._spacing)

    def render(self, frame: SceneFrame, *, t_s: float = 0.0, frame_index: int = 0,
               static_echo: np.ndarray | None = None, return_envelope: bool = False):
        """Render one volume.

        Parameters
        ----------
        frame : SceneFrame
        t_s, frame_index : acquisition time and index stored in the Volume; the
            index also seeds this frame's noise and blood decorrelation.
        static_echo : complex64 (nz, ny, nx), optional
            Precomputed echo of tissue that does not move (added, not modified).
        return_envelope : bool
            Also return the float32 envelope (amplitude after TGC, before log
            compression), shape (nz, ny, nx).

        Returns
        -------
        Volume, or (Volume, envelope)
        """
        if not isinstance(frame, SceneFrame):
            raise TypeError(f"frame must be a SceneFrame, got {type(frame).__name__}")
        shape = self.probe.shape_zyx
        if static_echo is not None:
            if static_echo.shape != shape or static_echo.dtype != np.complex64:
                raise ValueError(f"static_echo must be complex64 of shape {shape}")
            echo = static_echo.copy()
        else:
            echo = self.empty_echo()
        self.add_tissue(echo, frame.tissue)
        rng = np.random.default_rng([self.seed, int(frame_index), 0xB100D])
        offsets = self._random_offsets(rng, 2)
        impl = _kernels if self.backend == "numba" else _reference
        if frame.blood_echogenicity > 0:
            amp = np.full(shape[0], frame.blood_echogenicity, dtype=np.float32)
            impl.decorrelated_pass(echo, self.field, amp, offsets[0])
        if frame.target is not None:
            strings, boxes = self._pack_target(frame.target)
            impl.strings_pass(echo, strings, boxes, self.field, self._origin, self._spacing,
                              self.sigma_axial_mm, self.sigma_lateral_mm, self.sigma_elevation_mm,
                              self.probe.pyramidal)
        if frame.instrument is not None:
            ip = self._pack_instrument(frame.instrument, frame.instrument_pose)
            box = self._instrument_box(frame.instrument, frame.instrument_pose)
            if box[1] > box[0] and box[3] > box[2] and box[5] > box[4]:
                impl.instrument_pass(echo, ip, box, self.field, self._origin, self._spacing,
                                     self.sigma_axial_mm, self.sigma_lateral_mm, self.probe.pyramidal)
        power = np.empty(shape, dtype=np.float32)
        impl.power_pass(power, echo, self.field, self.attenuation, self.tgc,
                        np.float32(self.acoustics.noise_level), offsets[1])
        if self.backend == "numba":
            out = np.empty(shape, dtype=np.uint8)
            _kernels.compress_pass(out, power.view(np.uint32), self.lut, self._fov)
        else:
            out = _reference.compress(power, self._fov, self.acoustics.gain_db, self.acoustics.dynamic_range_db)
        if return_envelope:
            env = np.sqrt(power)
            if self.probe.pyramidal:
                env[~self._fov] = 0.0
        vol = Volume(out, self.probe.us_from_ijk, timestamp_s=float(t_s), frame_index=int(frame_index),
                     field_of_view=self.probe.field_of_view)
        return (vol, env) if return_envelope else vol

    # -- packing ----------------------------------------------------------------------
    def _random_offsets(self, rng: np.random.Generator, n: int) -> list[np.ndarray]:
        """Integer field offsets at least a quarter field away from zero on every axis."""
        fshape = np.asarray(self.field.shape)
        out = []
        for _ in range(n):
            off = rng.integers(fshape // 4, fshape - fshape // 4 + 1)
            out.append(off.astype(np.int64))
        return out

    def _box_around(self, center_mm: np.ndarray, radius_mm: float) -> np.ndarray:
        lo = np.full(3, -np.inf) if math.isinf(radius_mm) else center_mm - radius_mm
        hi = np.full(3, np.inf) if math.isinf(radius_mm) else center_mm + radius_mm
        return self._box_from_bounds(lo, hi)

    def _box_from_bounds(self, lo_mm: np.ndarray, hi_mm: np.ndarray) -> np.ndarray:
        """Voxel index box (k0, k1, j0, j1, i0, i1), half-open, clipped to the grid."""
        n = np.asarray(self.probe.shape_xyz)
        with np.errstate(invalid="ignore"):
            lo = np.floor((np.asarray(lo_mm) - self._origin) / self._spacing)
            hi = np.ceil((np.asarray(hi_mm) - self._origin) / self._spacing) + 1
        lo = np.clip(np.nan_to_num(lo, nan=0, neginf=0, posinf=n), 0, n).astype(np.int64)
        hi = np.clip(np.nan_to_num(hi, nan=0, neginf=0, posinf=n), 0, n).astype(np.int64)
        hi = np.maximum(hi, lo)
        return np.array([lo[2], hi[2], lo[1], hi[1], lo[0], hi[0]], dtype=np.int64)

    def _pack_instrument(self, instrument: Instrument, pose: InstrumentPlacement) -> np.ndarray:
        m = pose.us_from_instr
        ip = np.zeros(_kernels.INSTR_LEN)
        ip[0:3] = pose.tip_mm
        ip[3:6] = pose.direction
        ip[6:9] = m[:3, 0]
        ip[9:12] = m[:3, 1]
        ip[12] = instrument.radius_mm
        ip[13] = instrument.length_mm
        ip[14:22] = MATERIALS[instrument.material].as_array()
        mk = instrument.markers
        if mk is not None:
            ip[22] = 1.0
            ip[23:25] = mk.ring_offsets_mm
            ip[25] = mk.helix_start_mm
            ip[26] = mk.helix_pitch_mm
            ip[27] = mk.band_width_mm
            ip[28] = mk.height_mm
            ip[29] = MATERIALS[instrument.marker_material].lambert
        ip[30:33] = (0.37 * self.field.shape[2], 0.61 * self.field.shape[1], 0.29 * self.field.shape[0])
        return ip

    def _instrument_box(self, instrument: Instrument, pose: InstrumentPlacement) -> np.ndarray:
        """Voxels the shaft or its shadow can touch: the shaft's box, extended to the bottom."""
        ex = np.asarray(self.probe.extent_mm)
        seg = _clip_segment(pose.tip_mm, pose.direction, instrument.length_mm,
                            self._origin - ex, self._origin + 2 * ex)
        if seg is None:
            return np.zeros(6, dtype=np.int64)
        p0, p1 = seg
        margin = instrument.radius_mm + (instrument.markers.height_mm if instrument.markers else 0.0) \
            + 4.0 * float(self.sigma_lateral_mm.max()) + 1.0
        lo = np.minimum(p0, p1) - margin
        hi = np.maximum(p0, p1) + margin
        z_bottom = self._origin[2] + self._spacing[2] * self.probe.shape_zyx[0]
        if self.probe.pyramidal:  # the shadow fans out radially to the bottom
            for p in (p0, p1):
                if p[2] > 1e-3:
                    q = p * (z_bottom / p[2])
                    lo = np.minimum(lo, q - margin)
                    hi = np.maximum(hi, q + margin)
        hi[2] = max(hi[2], z_bottom)
        return self._box_from_bounds(lo, hi)

    def _pack_target(self, target: XTarget) -> tuple[np.ndarray, np.ndarray]:
        rows, boxes = [], []
        half = target.string_length_mm / 2
        margin = 3.0 * float(self.sigma_lateral_mm.max()) + target.string_diameter_mm
        for n, d in enumerate((target.direction1, target.direction2)):
            row = np.zeros(_kernels.STRING_LEN)
            row[0:3] = target.center_mm
            row[3:6] = d
            row[6] = half
            row[7] = target.string_diameter_mm / 2
            row[8] = target.echogenicity
            row[9:12] = (0.13 + 0.4 * n) * np.asarray(self.field.shape[::-1], dtype=float)
            rows.append(row)
            ends = np.stack([target.center_mm - half * d, target.center_mm + half * d])
            boxes.append(self._box_from_bounds(ends.min(0) - margin, ends.max(0) + margin))
        return np.stack(rows), np.stack(boxes)


def _clip_segment(p: np.ndarray, d: np.ndarray, length: float, lo: np.ndarray, hi: np.ndarray):
    """Clip the segment p + s d, s in [0, length], to the box [lo, hi]; None if outside."""
    s0, s1 = 0.0, float(length)
    for a in range(3):
        if abs(d[a]) < 1e-12:
            if p[a] < lo[a] or p[a] > hi[a]:
                return None
            continue
        t0, t1 = (lo[a] - p[a]) / d[a], (hi[a] - p[a]) / d[a]
        s0, s1 = max(s0, min(t0, t1)), min(s1, max(t0, t1))
        if s0 > s1:
            return None
    return p + s0 * d, p + s1 * d


def _grey_lut(acoustics: Acoustics) -> np.ndarray:
    """Grey level for each top-16-bit pattern of a float32 power (``_kernels.compress_pass``).

    Each entry is evaluated at the centre of its bin (relative error of the
    power within a bin < 2**-8, under 0.02 dB of amplitude).
    """
    bits = (np.arange(65536, dtype=np.uint32) << 15) | np.uint32(1 << 14)
    with np.errstate(invalid="ignore"):
        power = bits.view(np.float32).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        db = 10.0 * np.log10(power) + acoustics.gain_db
    v = 255.0 * (db + acoustics.dynamic_range_db) / acoustics.dynamic_range_db
    v = np.nan_to_num(v, nan=0.0, neginf=0.0, posinf=255.0)  # NaN patterns never occur for powers >= 0
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)
