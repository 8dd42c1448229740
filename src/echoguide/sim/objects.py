"""Things in the scanned field: instrument materials, instruments with passive markers, X target.

Material angular responses reproduce thesis Table 3.2 / Fig. 3.6 and the
observation of Huang et al. quoted in section 3.3: bare metal reflects
specularly and returns almost nothing beyond ~20 degrees from
perpendicular incidence; a tape coating scatters diffusely and stays
visible to 60 degrees; acrylic-coated steel, acetyl and wood lie between.
The echo amplitude of the leading surface at incidence angle ``a`` (between
the surface normal and the direction back to the transducer) is::

    A(a) = specular * exp(-a^2 / (2 w_s^2)) + rough * exp(-a^2 / (2 w_r^2)) + lambert * cos(a)

where the specular lobe is coherent (smooth) and the other two carry speckle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.markers import MarkerLayout

__all__ = ["Material", "MATERIALS", "MarkerLayout", "Instrument", "InstrumentPlacement", "XTarget"]


@dataclass(frozen=True)
class Material:
    """Acoustic behaviour of an instrument surface (amplitudes relative to a perfect specular echo)."""

    name: str
    specular: float
    specular_width_deg: float
    rough: float
    rough_width_deg: float
    lambert: float
    transmission: float
    """Amplitude fraction passing through the shaft (acoustic shadow behind it)."""
    reverberation: float
    """Amplitude of the first comet-tail echo below the shaft, relative to the surface echo."""
    reverberation_decay: float = 0.6

    def response(self, incidence_rad: np.ndarray | float) -> np.ndarray:
        """Surface echo amplitude at the given incidence angle(s) (rad)."""
        a = np.asarray(incidence_rad, dtype=float)
        ws, wr = math.radians(self.specular_width_deg), math.radians(self.rough_width_deg)
        return (self.specular * np.exp(-0.5 * (a / ws) ** 2) + self.rough * np.exp(-0.5 * (a / wr) ** 2)
                + self.lambert * np.maximum(np.cos(a), 0.0))

    def as_array(self) -> np.ndarray:
        """Packed parameters for the render kernel (angles in rad)."""
        return np.array([self.specular, math.radians(self.specular_width_deg), self.rough,
                         math.radians(self.rough_width_deg), self.lambert, self.transmission,
                         self.reverberation, self.reverberation_decay], dtype=np.float64)


# Lobe widths are set so that, over the tank's noise floor, each material's echo fades
# out near the angle where the thesis lost it (Fig. 3.6: acrylic 20, wood 30, acetyl 45
# degrees); tape stays diffuse (Lambertian) to 60 degrees and beyond.
MATERIALS: dict[str, Material] = {m.name: m for m in (
    Material("bare_steel", 1.0, 4.0, 0.0, 10.0, 0.001, 0.03, 0.5),
    Material("acrylic_steel", 0.6, 6.0, 0.15, 10.0, 0.002, 0.05, 0.35),
    Material("wood", 0.15, 8.0, 0.25, 12.0, 0.002, 0.10, 0.0),
    Material("acetyl", 0.3, 6.0, 0.3, 18.0, 0.003, 0.25, 0.08),
    Material("tape_steel", 0.05, 6.0, 0.0, 10.0, 0.35, 0.04, 0.25),
    # Chapter 3 anchor driver: 80 um fibreglass-embedded PTFE coating over steel.
    Material("ptfe_steel", 0.15, 5.0, 0.05, 15.0, 0.15, 0.04, 0.25),
    # Chapter 4 anchor driver: 0.3 mm heat-shrink tubing over a 1.5 mm steel tube.
    Material("heatshrink_steel", 0.2, 5.0, 0.1, 15.0, 0.3, 0.05, 0.2),
    # Passive markers: 800 um polyurethane foam (or wound wire), strongly diffuse.
    Material("foam", 0.0, 5.0, 0.0, 10.0, 1.0, 0.3, 0.0),
)}


@dataclass(frozen=True)
class Instrument:
    """A straight cylindrical instrument shaft, optionally with passive markers, as the simulator draws it.

    The geometry (``diameter_mm``, ``length_mm``, ``markers``) is what a tracker-side instrument
    description holds too (:class:`echoguide.instruments.InstrumentDescription`,
    :meth:`from_description`); ``material`` and ``marker_material`` (names in :data:`MATERIALS`)
    are the simulator's own: how the shaft's surface and the markers echo.
    """

    diameter_mm: float = 5.2
    material: str = "tape_steel"
    length_mm: float = 250.0
    markers: MarkerLayout | None = None
    marker_material: str = "foam"

    def __post_init__(self) -> None:
        if not (1.0 <= self.diameter_mm <= 12.0):
            raise ValueError(f"diameter_mm must be in [1, 12], got {self.diameter_mm}")
        if self.material not in MATERIALS:
            raise ValueError(f"unknown material {self.material!r}; choose from {sorted(MATERIALS)}")
        if not self.length_mm > 0:
            raise ValueError(f"length_mm must be positive, got {self.length_mm}")
        if self.marker_material not in MATERIALS:
            raise ValueError(f"unknown marker material {self.marker_material!r}; choose from {sorted(MATERIALS)}")

    @classmethod
    def from_description(cls, description, *, material: str = "tape_steel",
                         marker_material: str = "foam") -> "Instrument":
        """The simulator's instrument for a tracker-side description, in the given materials.

        ``description``: anything with ``diameter_mm``, ``length_mm`` and ``markers`` (a
        :class:`~echoguide.instruments.InstrumentDescription`, e.g. from
        :func:`echoguide.instruments.load_instrument`). Raises ValueError where the simulator
        cannot draw it (diameter outside [1, 12] mm).
        """
        return cls(diameter_mm=float(description.diameter_mm), material=material,
                   length_mm=float(description.length_mm), markers=description.markers,
                   marker_material=marker_material)

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0

    @classmethod
    def anchor_driver(cls) -> "Instrument":
        """Chapter 3 anchor driver: 14 gauge needle (2.1 mm) with PTFE coating and foam markers."""
        return cls(diameter_mm=2.1, material="ptfe_steel", markers=MarkerLayout())

    @classmethod
    def servo_anchor_driver(cls) -> "Instrument":
        """Chapter 4 anchor driver: 1.5 mm steel tube in heat-shrink, wire markers."""
        return cls(diameter_mm=1.5, material="heatshrink_steel",
                   markers=MarkerLayout(ring_offsets_mm=(3.0, 7.0), helix_start_mm=10.0, helix_pitch_mm=8.0,
                                        band_width_mm=1.0, height_mm=0.5))


@dataclass(frozen=True)
class InstrumentPlacement:
    """Pose of an instrument in the us frame.

    ``direction`` is the unit shaft axis from the tip back toward the handle;
    ``roll_rad`` follows :func:`echoguide.geometry.frame_from_axis`.
    """

    tip_mm: np.ndarray
    direction: np.ndarray
    roll_rad: float = 0.0

    def __post_init__(self) -> None:
        tip = np.asarray(self.tip_mm, dtype=float).reshape(-1)
        d = np.asarray(self.direction, dtype=float).reshape(-1)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise ValueError(f"tip_mm must be 3 finite numbers, got {self.tip_mm!r}")
        n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
        if not (math.isfinite(n) and n > 1e-9):
            raise ValueError(f"direction must be a non-zero 3-vector, got {self.direction!r}")
        if not math.isfinite(self.roll_rad):
            raise ValueError("roll_rad must be finite")
        object.__setattr__(self, "tip_mm", tip)
        object.__setattr__(self, "direction", d / n)
        object.__setattr__(self, "roll_rad", float(self.roll_rad) % (2 * math.pi))

    @property
    def us_from_instr(self) -> np.ndarray:
        return geometry.frame_from_axis(self.tip_mm, self.direction, self.roll_rad)

    @classmethod
    def from_angles(cls, tip_mm, theta_rad: float, phi_rad: float, roll_rad: float = 0.0) -> "InstrumentPlacement":
        """Pose whose shaft direction is Eq. 3.10's (theta, phi)."""
        return cls(tip_mm, geometry.direction_from_angles(theta_rad, phi_rad), roll_rad)


@dataclass(frozen=True)
class XTarget:
    """Thesis chapter 4 target: two perpendicular strings crossing at ``center_mm``."""

    center_mm: np.ndarray
    direction1: np.ndarray
    direction2: np.ndarray
    string_length_mm: float = 14.0
    string_diameter_mm: float = 0.6
    echogenicity: float = 0.25

    def __post_init__(self) -> None:
        c = np.asarray(self.center_mm, dtype=float).reshape(-1)
        d1 = np.asarray(self.direction1, dtype=float).reshape(-1)
        d2 = np.asarray(self.direction2, dtype=float).reshape(-1)
        if c.shape != (3,) or d1.shape != (3,) or d2.shape != (3,):
            raise ValueError("center_mm, direction1 and direction2 must be 3-vectors")
        d1 = d1 / np.linalg.norm(d1)
        d2 = d2 - np.dot(d2, d1) * d1  # make exactly perpendicular
        d2 = d2 / np.linalg.norm(d2)
        object.__setattr__(self, "center_mm", c)
        object.__setattr__(self, "direction1", d1)
        object.__setattr__(self, "direction2", d2)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.direction1, self.direction2)

    @property
    def us_from_target(self) -> np.ndarray:
        """Right-handed frame: x = string 1, z = normal (d1 x d2), origin at the crossing."""
        m = np.eye(4)
        m[:3, 0] = self.direction1
        m[:3, 1] = np.cross(self.normal, self.direction1)
        m[:3, 2] = self.normal
        m[:3, 3] = self.center_mm
        return m

    def moved(self, displacement_mm) -> "XTarget":
        return XTarget(self.center_mm + np.asarray(displacement_mm, dtype=float), self.direction1,
                       self.direction2, self.string_length_mm, self.string_diameter_mm, self.echogenicity)
