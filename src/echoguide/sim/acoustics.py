"""Image formation: point spread function, speckle, attenuation, TGC, noise, log compression.

The simulator follows the convolution model of COLE / SIMUS-style fast
simulators: the complex (IQ, baseband) echo is the convolution of a field of
complex scatterer amplitudes with a separable Gaussian pulse-echo point
spread function whose lateral and elevation widths grow with depth. With
circular complex Gaussian scatterers the result is fully developed speckle
(Rayleigh envelope, mean/std = 1.91).

Convolution is the expensive part, so it is done once per scene: a periodic
unit-variance speckle field is computed at construction and every echogenic
object samples it in its own material coordinates (so its speckle moves with
it). Decorrelating echoes (flowing blood, electronic noise) sample the same
field at random integer offsets drawn per frame. See ``docs`` in the module
functions for the approximations this makes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from echoguide.sim.probe import ProbeGeometry

__all__ = ["Acoustics", "PsfWidths", "speckle_field", "depth_gains", "log_compress"]

SPEED_OF_SOUND_MM_S = 1.54e6
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class Acoustics:
    """Acoustic and display settings of the simulated scanner.

    Parameters
    ----------
    frequency_mhz : float
        Centre frequency (thesis probe: 2-4 MHz).
    pulse_cycles : float
        Pulse length in cycles; the axial PSF FWHM is ``cycles * wavelength / 2``.
    aperture_lateral_mm, aperture_elevation_mm : float
        Effective aperture sizes; the lateral/elevation PSF FWHM at depth z is
        ``min_width + wavelength * z / aperture``.
    attenuation_db_cm_mhz : float
        One-way attenuation of the medium (soft tissue ~0.5, water ~0.002).
    tgc_compensation : float
        Fraction of the round-trip attenuation the time-gain compensation undoes (0..1).
    noise_level : float
        RMS amplitude of the electronic noise added before TGC, relative to the
        brightest specular echo (amplitude 1).
    dynamic_range_db : float
        Log-compression range mapped onto 0..255.
    gain_db : float
        Display gain: amplitude 1 maps to ``255 * (gain_db + range) / range``, clipped.
    """

    frequency_mhz: float = 3.0
    pulse_cycles: float = 2.0
    aperture_lateral_mm: float = 20.0
    aperture_elevation_mm: float = 12.0
    min_width_lateral_mm: float = 0.8
    min_width_elevation_mm: float = 1.0
    attenuation_db_cm_mhz: float = 0.5
    tgc_compensation: float = 0.9
    noise_level: float = 0.0007
    dynamic_range_db: float = 55.0
    gain_db: float = 0.0

    def __post_init__(self) -> None:
        if not 0.5 <= self.frequency_mhz <= 20:
            raise ValueError(f"frequency_mhz must be in [0.5, 20], got {self.frequency_mhz}")
        positive = ("pulse_cycles", "aperture_lateral_mm", "aperture_elevation_mm",
                    "min_width_lateral_mm", "min_width_elevation_mm", "dynamic_range_db")
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if not (0 <= self.attenuation_db_cm_mhz <= 5):
            raise ValueError(f"attenuation_db_cm_mhz must be in [0, 5], got {self.attenuation_db_cm_mhz}")
        if not (0 <= self.tgc_compensation <= 1):
            raise ValueError(f"tgc_compensation must be in [0, 1], got {self.tgc_compensation}")
        if not (0 <= self.noise_level < 1):
            raise ValueError(f"noise_level must be in [0, 1), got {self.noise_level}")

    @property
    def wavelength_mm(self) -> float:
        return SPEED_OF_SOUND_MM_S / (self.frequency_mhz * 1e6)

    def psf_fwhm_mm(self, depth_mm: np.ndarray | float) -> "PsfWidths":
        """Pulse-echo PSF full widths at half maximum at ``depth_mm``."""
        z = np.maximum(np.asarray(depth_mm, dtype=float), 0.0)
        lam = self.wavelength_mm
        axial = np.full_like(z, self.pulse_cycles * lam / 2.0)
        lateral = self.min_width_lateral_mm + lam * z / self.aperture_lateral_mm
        elevation = self.min_width_elevation_mm + lam * z / self.aperture_elevation_mm
        return PsfWidths(axial_mm=axial, lateral_mm=lateral, elevation_mm=elevation)

    def psf_sigma_mm(self, depth_mm: np.ndarray | float) -> "PsfWidths":
        """Gaussian standard deviations of the PSF *amplitude* at ``depth_mm``."""
        w = self.psf_fwhm_mm(depth_mm)
        return PsfWidths(w.axial_mm / _FWHM_PER_SIGMA, w.lateral_mm / _FWHM_PER_SIGMA,
                         w.elevation_mm / _FWHM_PER_SIGMA)


@dataclass(frozen=True)
class PsfWidths:
    """PSF widths (mm) along the beam (axial), lateral (x) and elevation (y)."""

    axial_mm: np.ndarray
    lateral_mm: np.ndarray
    elevation_mm: np.ndarray


def _field_shape(shape_zyx: tuple[int, int, int], max_lateral: int = 128, max_depth: int = 256):
    """Power-of-two field shape (fz, fy, fx): wrapping becomes a bit mask in the kernels."""
    def pow2(n: int, cap: int) -> int:
        return min(1 << max(int(n - 1).bit_length(), 3), cap)
    nz, ny, nx = shape_zyx
    return (pow2(nz, max_depth), pow2(ny, max_lateral), pow2(nx, max_lateral))


def speckle_field(probe: ProbeGeometry, acoustics: Acoustics, rng: np.random.Generator) -> np.ndarray:
    """Periodic complex speckle field: scatterers convolved with the depth-dependent PSF.

    Complex circular Gaussian scatterers, one per voxel of the probe grid
    (their sum within a resolution cell is Gaussian whatever their density,
    so the speckle is fully developed), convolved with a separable Gaussian
    PSF: the axial width is constant, the lateral and elevation widths are
    those of depth ``k * sz`` for each depth slice ``k``. Boundaries wrap so
    the field tiles space seamlessly. Each axis is a power of two (at most
    256 deep, 128 across) so kernels wrap indices with a mask.

    The baseband PSF carries no carrier term: for circular Gaussian
    scatterers the carrier's phase ramp leaves the statistics unchanged.

    Returns
    -------
    field : ndarray, complex64, shape (fz, fy, fx)
        Unit mean power (E|S|^2 = 1) over the whole field.
    """
    fz, fy, fx = _field_shape(probe.shape_zyx)
    sx, sy, sz = probe.spacing_mm
    scat = (rng.standard_normal((fz, fy, fx), dtype=np.float32)
            + 1j * rng.standard_normal((fz, fy, fx), dtype=np.float32)).astype(np.complex64)
    depth = probe.origin_mm[2] + sz * np.arange(fz)
    sig = acoustics.psf_sigma_mm(depth)
    out = np.empty_like(scat)
    for part in ("real", "imag"):
        a = getattr(scat, part).copy()
        a = ndimage.gaussian_filter1d(a, float(sig.axial_mm[0] / sz), axis=0, mode="wrap", truncate=3.0)
        for k in range(fz):
            a[k] = ndimage.gaussian_filter1d(a[k], float(sig.lateral_mm[k] / sx), axis=1, mode="wrap", truncate=3.0)
            a[k] = ndimage.gaussian_filter1d(a[k], float(sig.elevation_mm[k] / sy), axis=0, mode="wrap", truncate=3.0)
        if part == "real":
            out.real = a
        else:
            out.imag = a
    # Normalise depth slice by depth slice: the filtered variance depends on the
    # kernel widths, and each slice should have unit mean power.
    power = np.mean(np.abs(out) ** 2, axis=(1, 2), keepdims=True)
    out /= np.sqrt(power).astype(np.float32)
    return out


def depth_gains(probe: ProbeGeometry, acoustics: Acoustics) -> tuple[np.ndarray, np.ndarray]:
    """Round-trip attenuation and TGC gain per depth slice.

    Returns
    -------
    attenuation, tgc : ndarray, float32, shape (nz,)
        Echo amplitude factor from attenuation at each slice's depth, and the
        receiver gain applied after the noise is added. ``attenuation * tgc``
        is the net gain of a tissue echo; TGC undoes ``tgc_compensation`` of
        the attenuation (in dB).
    """
    z_cm = (probe.origin_mm[2] + probe.spacing_mm[2] * np.arange(probe.shape_zyx[0])) / 10.0
    loss_db = 2.0 * acoustics.attenuation_db_cm_mhz * acoustics.frequency_mhz * z_cm
    att = 10.0 ** (-loss_db / 20.0)
    tgc = 10.0 ** (acoustics.tgc_compensation * loss_db / 20.0)
    return att.astype(np.float32), tgc.astype(np.float32)


def log_compress(amplitude: np.ndarray, acoustics: Acoustics) -> np.ndarray:
    """Map echo amplitude to uint8: ``255 * (20 log10(A) + gain + range) / range``, clipped.

    Reference for the kernel's fused version (amplitude 1 is a strong specular echo).
    """
    a = np.maximum(np.asarray(amplitude, dtype=np.float64), 1e-12)
    db = 20.0 * np.log10(a) + acoustics.gain_db
    v = 255.0 * (db + acoustics.dynamic_range_db) / acoustics.dynamic_range_db
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)
