"""The NCC gate of thesis section 3.2.2: a projection along the candidate axis vs. a template.

The cross-section image is the mean of the volume along the candidate
segment, sampled on a square grid in the plane perpendicular to the axis
(``u``: toward the transducer, ``w = d x u``). The instrument's template is
its expected appearance there: the leading half of the shaft's rim (the
echo of a cylinder comes from the surface facing the probe), blurred by the
point spread function. Eq. 3.12 compares the two.
"""

from __future__ import annotations

import functools

import numpy as np

from echoguide.track.search import perturbation_basis

__all__ = ["ncc", "shaft_template", "shaft_template_bank", "ridge_ratio", "cross_section_grid", "cross_section_basis",
           "PSF_AXIAL_SIGMAS_MM", "PSF_LATERAL_SIGMAS_MM", "DISPLAY_RANGES_DB", "RIM_LOBES_DEG"]

#: Axial PSF widths (Gaussian sigma, mm) the adaptive gate considers: the pulse-echo envelope of
#: 2-10 MHz probes at 50-90 % fractional bandwidth (-6 dB axial resolution c / (2 B f0) ~ 0.15-1 mm,
#: sigma = FWHM / 2.355), broadened by voxel spacings up to ~1 mm.
PSF_AXIAL_SIGMAS_MM = (0.2, 0.28, 0.4, 0.56, 0.8, 1.1, 1.5)
#: Lateral / elevation PSF widths (sigma, mm): lambda F# from 0.15 mm x 2 (10 MHz, F# 2) to 0.77 mm x 8
#: (2 MHz, a 10 mm matrix aperture at 80 mm depth), -6 dB widths ~ 0.5-6 mm.
PSF_LATERAL_SIGMAS_MM = (0.4, 0.5, 0.63, 0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.2, 4.0)
#: Displayed dynamic ranges (dB) of the log-compressed volume: how far down the PSF's skirt shows.
DISPLAY_RANGES_DB = (20.0, 35.0, 50.0)
#: Rim responses: diffuse (Lambertian, None) and specular lobes (degrees) of bare or lacquered metal.
RIM_LOBES_DEG = (None, 15.0)


def ncc(p: np.ndarray, q: np.ndarray) -> float:
    """Normalised cross-correlation (Eq. 3.12) of two equally shaped arrays; 0 if either is flat."""
    p = np.asarray(p, dtype=np.float64).ravel()
    q = np.asarray(q, dtype=np.float64).ravel()
    if p.shape != q.shape:
        raise ValueError(f"ncc: shapes differ, {p.shape} vs {q.shape}")
    p = p - p.mean()
    q = q - q.mean()
    den = np.sqrt(np.dot(p, p) * np.dot(q, q))
    return float(np.dot(p, q) / den) if den > 0 else 0.0


def cross_section_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, w): u toward the transducer perpendicular to the axis, w = d x u
    (:func:`echoguide.geometry.roll_reference`)."""
    return perturbation_basis(direction)


def cross_section_grid(half_width_mm: float, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (a along u, b along w), each (n, n), centred on the axis."""
    n = int(round(2 * half_width_mm / pixel_mm)) + 1
    c = (np.arange(n) - (n - 1) / 2) * pixel_mm
    a, b = np.meshgrid(c, c, indexing="ij")
    return a, b


def ridge_ratio(radius_mm: float, blur_u_mm: float, blur_w_mm: float, dynamic_range_db: float,
                rim_lobe_deg: float | None, side_offset_mm: float) -> float:
    """How much of a ridge an ideal shaft is in the display: (line - brightest side line) / line, where the line
    runs along the leading surface and the side lines ``side_offset_mm`` beside it (toward the probe and
    across; not behind it, where shadow or reverberation lie), on the log-compressed template (0 = background)."""
    r, o = radius_mm, side_offset_mm
    a = np.array([r, r, r, r + o])
    b = np.array([0.0, o, -o, 0.0])
    amp = _rim_image(a, b, r, blur_u_mm, blur_w_mm, rim_lobe_deg)
    t = _log_compress(amp, dynamic_range_db)
    return float((t[0] - t[1:].max()) / t[0]) if t[0] > 0 else 0.0


def shaft_template(radius_mm: float, half_width_mm: float, pixel_mm: float, *, blur_u_mm: float = 0.5,
                   blur_w_mm: float = 0.9, dynamic_range_db: float = 25.0,
                   rim_lobe_deg: float | None = None) -> np.ndarray:
    """Expected cross-section of a shaft of ``radius_mm``: its probe-facing rim, PSF-blurred.

    The rim's echo amplitude falls with the angle ``psi`` from the probe
    direction: as ``cos(psi)`` for a diffuse surface (``rim_lobe_deg=None``),
    or as a Gaussian lobe of ``rim_lobe_deg`` for a specular one (bare or
    lacquered metal returns only the strip of rim facing the probe).
    Scanners display it log-compressed, so the template is too, over
    ``dynamic_range_db``. The defaults are the one fixed template of the
    thesis-style gate (``InstrumentModel(gate="thesis")``), chosen on
    echoguide's own simulator; the default gate fits the PSF to the data
    instead (:func:`shaft_template_bank`).

    Returns an (n, n) image on :func:`cross_section_grid` (rows along u, the
    direction toward the transducer, first row farthest from it), in [0, 1].
    """
    a, b = cross_section_grid(half_width_mm, pixel_mm)
    return _log_compress(_rim_image(a, b, radius_mm, blur_u_mm, blur_w_mm, rim_lobe_deg), dynamic_range_db)


def _log_compress(amp: np.ndarray, dynamic_range_db: float) -> np.ndarray:
    amp = amp / amp.max()
    return np.clip(1.0 + (20.0 / dynamic_range_db) * np.log10(np.maximum(amp, 1e-12)), 0.0, 1.0)


def _rim_image(a, b, radius_mm, blur_u_mm, blur_w_mm, rim_lobe_deg):
    """Echo amplitude of the probe-facing rim on the pixel grid (a along u, b along w), unnormalised."""
    # Evaluate the rim on a fine set of points and splat it with an anisotropic Gaussian.
    psi = np.linspace(-np.pi / 2, np.pi / 2, 181)
    rim_u, rim_w = radius_mm * np.cos(psi), radius_mm * np.sin(psi)
    if rim_lobe_deg is None:
        weight = np.cos(psi)
    else:
        weight = np.exp(-0.5 * (psi / np.radians(rim_lobe_deg)) ** 2)
    # separable Gaussian: exp(-(a - ru)^2 / 2su^2) exp(-(b - rw)^2 / 2sw^2), summed over the rim points
    gu = np.exp(-0.5 * ((a[..., None] - rim_u) / blur_u_mm) ** 2)
    gw = np.exp(-0.5 * ((b[..., None] - rim_w) / blur_w_mm) ** 2)
    return (gu * gw) @ weight


@functools.lru_cache(maxsize=16)
def shaft_template_bank(radius_mm: float, half_width_mm: float, pixel_mm: float, *,
                        axial_sigmas_mm=PSF_AXIAL_SIGMAS_MM, lateral_sigmas_mm=PSF_LATERAL_SIGMAS_MM,
                        dynamic_ranges_db=DISPLAY_RANGES_DB, rim_lobes_deg=RIM_LOBES_DEG):
    """Templates of the shaft's cross-section for every PSF, display range and rim response given.

    The gate of :class:`~echoguide.track.InstrumentTracker` takes the best NCC over this bank:
    the cross-section's appearance is the rim convolved with the scanner's PSF and displayed
    log-compressed over its dynamic range, none of which is known in advance, so the gate fits
    them to each candidate (a generalised likelihood-ratio test over a bounded, physically
    plausible family: see the module constants for the ranges and their sources).

    Returns
    -------
    templates : (n_templates, n, n) ndarray in [0, 1]
        On :func:`cross_section_grid` (rows along u).
    params : tuple of (blur_u_mm, blur_w_mm, dynamic_range_db, rim_lobe_deg)
    """
    a, b = cross_section_grid(half_width_mm, pixel_mm)
    out, params = [], []
    for lobe in rim_lobes_deg:
        for su in axial_sigmas_mm:
            for sw in lateral_sigmas_mm:
                amp = _rim_image(a, b, radius_mm, su, sw, lobe)
                for dr in dynamic_ranges_db:
                    out.append(_log_compress(amp, dr))
                    params.append((float(su), float(sw), float(dr), lobe))
    bank = np.stack(out)
    bank.flags.writeable = False
    return bank, tuple(params)
