"""The NCC gate of thesis section 3.2.2: a projection along the candidate axis vs. a template.

The cross-section image is the mean of the volume along the candidate
segment, sampled on a square grid in the plane perpendicular to the axis
(``u``: toward the transducer, ``w = d x u``). The instrument's template is
its expected appearance there: the leading half of the shaft's rim (the
echo of a cylinder comes from the surface facing the probe), blurred by the
point spread function. Eq. 3.12 compares the two.
"""

from __future__ import annotations

import numpy as np

from echoguide.track.search import perturbation_basis

__all__ = ["ncc", "shaft_template", "cross_section_grid", "cross_section_basis"]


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


def shaft_template(radius_mm: float, half_width_mm: float, pixel_mm: float, *, blur_u_mm: float = 0.5,
                   blur_w_mm: float = 0.9, dynamic_range_db: float = 25.0,
                   rim_lobe_deg: float | None = None) -> np.ndarray:
    """Expected cross-section of a shaft of ``radius_mm``: its probe-facing rim, PSF-blurred.

    The rim's echo amplitude falls with the angle ``psi`` from the probe
    direction: as ``cos(psi)`` for a diffuse surface (``rim_lobe_deg=None``),
    or as a Gaussian lobe of ``rim_lobe_deg`` for a specular one (bare or
    lacquered metal returns only the strip of rim facing the probe).
    Scanners display it log-compressed, so the template is too, over
    ``dynamic_range_db``. The default blurs and range maximise the worst-case
    NCC over simulated tank and heart instruments.

    Returns an (n, n) image on :func:`cross_section_grid` (rows along u, the
    direction toward the transducer, first row farthest from it), in [0, 1].
    """
    a, b = cross_section_grid(half_width_mm, pixel_mm)
    # Evaluate the rim on a fine set of points and splat it with an anisotropic Gaussian.
    psi = np.linspace(-np.pi / 2, np.pi / 2, 181)
    rim_u, rim_w = radius_mm * np.cos(psi), radius_mm * np.sin(psi)
    if rim_lobe_deg is None:
        weight = np.cos(psi)
    else:
        weight = np.exp(-0.5 * (psi / np.radians(rim_lobe_deg)) ** 2)
    img = np.zeros_like(a)
    for ru, rw, wt in zip(rim_u, rim_w, weight):
        img += wt * np.exp(-0.5 * (((a - ru) / blur_u_mm) ** 2 + ((b - rw) / blur_w_mm) ** 2))
    amp = img / img.max()
    return np.clip(1.0 + (20.0 / dynamic_range_db) * np.log10(np.maximum(amp, 1e-12)), 0.0, 1.0)
