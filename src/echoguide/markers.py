"""Passive instrument markers (thesis section 3.2.3, Fig. 3.3): the layout shared by simulator and tracker.

Geometry only: what the markers are made of, and so how the simulator draws them, is the
simulator's (:attr:`echoguide.sim.Instrument.marker_material`). An instrument description file
(:mod:`echoguide.instruments`) gives a layout for a real instrument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MarkerLayout"]


@dataclass(frozen=True)
class MarkerLayout:
    """Passive markers of thesis Fig. 3.3: two rings near the tip and a helical third marker.

    Offsets are distances along the shaft from the tip (mm). The helix makes
    one turn over ``helix_pitch_mm`` starting at ``helix_start_mm``; in the
    instrument frame (z along the shaft, x at roll 0) it sits at azimuth
    ``alpha`` at offset ``helix_start_mm + helix_pitch_mm * alpha / (2 pi)``.
    The part seen by the probe is the one facing it, at azimuth ``-roll``, so
    its offset, and the ratio x2/x1 of the thesis, is linear in the roll angle
    (:meth:`helix_visible_offset_mm`, :meth:`roll_from_helix_offset`).
    """

    ring_offsets_mm: tuple[float, float] = (3.0, 8.0)
    helix_start_mm: float = 11.0
    helix_pitch_mm: float = 10.0
    band_width_mm: float = 1.2
    height_mm: float = 0.8

    def __post_init__(self) -> None:
        r1, r2 = (float(v) for v in self.ring_offsets_mm)
        if not (0 <= r1 < r2 < self.helix_start_mm):
            raise ValueError("marker offsets must satisfy 0 <= ring1 < ring2 < helix_start_mm")
        if not (self.helix_pitch_mm > 0 and self.band_width_mm > 0 and self.height_mm >= 0):
            raise ValueError("helix_pitch_mm and band_width_mm must be > 0, height_mm >= 0")

    @property
    def tip_offset_mm(self) -> float:
        """Distance from the tip to the nearest ring (thesis: 3 mm)."""
        return float(self.ring_offsets_mm[0])

    def helix_visible_offset_mm(self, roll_rad: float) -> float:
        """Offset from the tip of the helix point facing the probe, for ``roll_rad``."""
        alpha = (-roll_rad) % (2 * math.pi)
        return self.helix_start_mm + self.helix_pitch_mm * alpha / (2 * math.pi)

    def roll_from_helix_offset(self, offset_mm: float) -> float:
        """Inverse of :meth:`helix_visible_offset_mm`: roll in [0, 2 pi)."""
        alpha = 2 * math.pi * (offset_mm - self.helix_start_mm) / self.helix_pitch_mm
        return (-alpha) % (2 * math.pi)

    def marker_offsets_mm(self, roll_rad: float) -> np.ndarray:
        """Offsets (3,) from the tip of ring 1, ring 2 and the visible helix point."""
        return np.array([*self.ring_offsets_mm, self.helix_visible_offset_mm(roll_rad)], dtype=float)
