"""Mitral annulus motion and the servo-tank cam that mimics it (thesis 4.1.3).

The thesis segmented the mitral annulus in 20 transthoracic 3D volumes (25
volumes/s, one beat), averaged the 50 annulus points of each volume into a
centroid and ran a PCA on the centroid track: covariance eigenvalues
(21.75, 5.49, 2.97) mm^2, the first principal component (PC1) carrying ~72 %
of the variance (the thesis rounds to 70 %), and frequency content up to
~10 Hz at 60 bpm (section 4.4). The tank experiment reproduced PC1 with a cam
and follower driven by a motor at 20, 40 and 60 bpm.

This module models that centroid:

* :class:`PhaseTemplate` -- zero-mean Fourier series in cardiac phase.
* :func:`mitral_template` -- the annulus template in its PC frame: three
  components with harmonics 1..10, exactly uncorrelated over a cycle, with
  variances equal to the requested eigenvalues.
* :class:`MitralMotion` -- the template driven by a
  :class:`~echoguide.sim.cardiac.CardiacRhythm` (so the heart rate, its
  variability, premature beats and the systole-preserving time warp all come
  from the rhythm).
* :class:`CamProfile` -- the 1-D cam: PC1 along the cam axis, turned at a
  constant rate by a motor (or by a rhythm).

Template design
---------------
``_RAW_FOURIER`` below is the design table: cosine/sine coefficients
(harmonics 1..10) of three shapes, computed once (and rounded to 4 decimals)
as the Fourier series of smootherstep curves through these (phase, value)
knots:

* PC1, displacement toward the apex (positive = apical): rest at end-diastole,
  fast systolic excursion (0.03 -> 0.30: 0 -> 1), held through isovolumic
  relaxation, rapid return with the E wave (0.36 -> 0.50: 1 -> 0.30),
  diastasis (0.22 at 0.62, 0.26 at 0.80), atrial kick (A wave) overshooting
  toward the atrium (-0.06 at 0.90) and settling back to 0 at 0.97.
* PC2: (0, 0) (0.18, 1) (0.34, 0.2) (0.46, -0.6) (0.62, 0) (0.86, 0.3)
  (0.95, -0.1) (1, 0) -- a smaller systolic/early-diastolic swing.
* PC3: (0, 0) (0.1, -0.5) (0.25, 0.6) (0.42, 0.1) (0.55, 0.5) (0.75, -0.2)
  (0.9, 0.3) (1, 0) -- a still smaller, faster wobble.

:func:`mitral_template` Gram-Schmidt-orthogonalises the three coefficient
vectors (PC1 first, so its shape is kept) and scales each to its eigenvalue.
For real Fourier series with harmonics <= H the covariance over one cycle is
``0.5 * sum_h (a_h a'_h + b_h b'_h)``, and this equals the covariance of any
uniform sampling of the cycle with more than ``2 H = 20`` samples, so the
orthogonality and the variances hold exactly both for the continuous cycle
and for, e.g., 25 samples per beat (the thesis' 25 volumes/s at 60 bpm).
A PCA of the displacement therefore recovers the PC axes and the eigenvalues.
(The thesis' 20 volumes per beat resolve at most 10 harmonics, hence
``N_HARMONICS = 10``; at exactly 20 samples per beat the 10th harmonic sits
at the Nyquist frequency and the sampled variances are no longer exact.)

Frames
------
Displacements are in the PC frame by default (column 0 = PC1, 1 = PC2,
2 = PC3). Pass ``scene_from_pc`` (a 3x3 rotation whose columns are the PC
axes expressed in the scene frame) and ``frame="scene"`` to get
``scene_from_pc @ d_pc``. Displacements are about the mean position; add the
annulus centre yourself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from echoguide.sim.cardiac import (
    CardiacRhythm,
    _phase_array,
    _real_array,
    _real_scalar,
)

__all__ = [
    "THESIS_EIGENVALUES_MM2",
    "N_HARMONICS",
    "PhaseTemplate",
    "mitral_template",
    "MitralMotion",
    "CamProfile",
]

THESIS_EIGENVALUES_MM2 = (21.75, 5.49, 2.97)
"""Covariance eigenvalues of the annulus centroid (thesis 4.1.3), mm^2."""

N_HARMONICS = 10
"""Harmonics of the cardiac rate in the template (10 Hz content at 60 bpm)."""

# Design table, shape (3 components, 10 harmonics, [cos, sin]); arbitrary
# units (rescaled by mitral_template). See the module docstring.
_RAW_FOURIER = (
    (  # PC1: toward the apex
        (-0.2381, 0.3311),
        (-0.2288, -0.1215),
        (0.0478, -0.0107),
        (0.0083, 0.0102),
        (0.0539, -0.0163),
        (0.0005, 0.0119),
        (-0.0020, -0.0287),
        (-0.0021, 0.0074),
        (-0.0103, -0.0023),
        (0.0019, 0.0061),
    ),
    (  # PC2
        (0.3030, 0.2216),
        (-0.3632, 0.1713),
        (-0.1013, -0.0653),
        (-0.1041, 0.0211),
        (0.0485, -0.0453),
        (0.0093, 0.0396),
        (0.0011, -0.0097),
        (0.0336, -0.0155),
        (0.0114, 0.0099),
        (0.0031, -0.0136),
    ),
    (  # PC3
        (-0.2008, 0.0685),
        (-0.0126, -0.1149),
        (-0.0022, -0.3268),
        (0.0617, 0.0197),
        (0.0241, 0.0393),
        (0.0037, 0.0441),
        (-0.0080, 0.0215),
        (0.0016, 0.0061),
        (-0.0003, -0.0011),
        (0.0054, 0.0133),
    ),
)

_FRAMES = ("pc", "scene")


# --------------------------------------------------------------------------
# Fourier template


@dataclass(frozen=True, eq=False)
class PhaseTemplate:
    """Zero-mean periodic waveforms as Fourier series in cardiac phase.

    ``x_c(phase) = sum_h cos_mm[c, h-1] cos(2 pi h phase) + sin_mm[c, h-1] sin(2 pi h phase)``
    for harmonics ``h = 1 .. n_harmonics``.

    Parameters
    ----------
    cos_mm, sin_mm : array_like, shape (n_components, n_harmonics)
        Cosine and sine coefficients (mm).
    """

    cos_mm: np.ndarray
    sin_mm: np.ndarray

    def __post_init__(self):
        cos_mm = _real_array(self.cos_mm, "cos_mm")
        sin_mm = _real_array(self.sin_mm, "sin_mm")
        if cos_mm.ndim != 2 or cos_mm.shape != sin_mm.shape or cos_mm.shape[1] < 1:
            raise ValueError(
                "cos_mm and sin_mm must both have shape (n_components, n_harmonics), "
                f"got {cos_mm.shape} and {sin_mm.shape}"
            )
        for name, arr in (("cos_mm", cos_mm), ("sin_mm", sin_mm)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_components(self):
        return self.cos_mm.shape[0]

    @property
    def n_harmonics(self):
        return self.cos_mm.shape[1]

    def covariance_mm2(self):
        """Covariance of the components over one cycle, shape (n_components, n_components).

        Exact for the continuous cycle and for any uniform sampling of it
        with more than ``2 * n_harmonics`` samples.
        """
        return 0.5 * (self.cos_mm @ self.cos_mm.T + self.sin_mm @ self.sin_mm.T)

    def derivative(self, phase, order=0):
        """``order``-th derivative with respect to phase, shape ``phase.shape + (n_components,)``.

        Parameters
        ----------
        phase : float or array_like, any shape
            Cardiac phase (period 1; any real value).
        order : int
            0 for the value (mm), 1 for mm/cycle, 2 for mm/cycle^2.
        """
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
        phase = _phase_array(phase)
        h = np.arange(1, self.n_harmonics + 1)
        w = 2.0 * np.pi * h  # rad per cycle
        angle = phase[..., None] * w  # (..., H)
        c, s = np.cos(angle), np.sin(angle)
        if order == 0:
            basis_c, basis_s = c, s
        elif order == 1:
            basis_c, basis_s = -w * s, w * c
        else:
            basis_c, basis_s = -(w**2) * c, -(w**2) * s
        return (basis_c @ self.cos_mm.T + basis_s @ self.sin_mm.T)[()]

    def value(self, phase):
        """Waveform values (mm), shape ``phase.shape + (n_components,)``."""
        return self.derivative(phase, order=0)


def _gram_schmidt_rows(vectors):
    """Orthogonalise rows in order (the first row is kept as is)."""
    out = []
    for v in vectors:
        w = v.astype(np.float64).copy()
        for q in out:
            w -= (w @ q) / (q @ q) * q
        out.append(w)
    return np.array(out)


def mitral_template(eigenvalues_mm2=THESIS_EIGENVALUES_MM2):
    """The mitral annulus centroid template in its principal-component frame.

    Parameters
    ----------
    eigenvalues_mm2 : sequence of 3 floats
        Variances (mm^2) of PC1, PC2, PC3 over a cycle; > 0. Default: the
        thesis' (21.75, 5.49, 2.97).

    Returns
    -------
    PhaseTemplate
        Three components, harmonics 1..10, zero mean, exactly uncorrelated,
        ``covariance_mm2() == diag(eigenvalues_mm2)`` (up to rounding).
    """
    ev = _real_array(eigenvalues_mm2, "eigenvalues_mm2")
    if ev.shape != (3,) or np.any(ev <= 0):
        raise ValueError(f"eigenvalues_mm2 must be 3 positive variances, got {ev!r}")
    raw = np.asarray(_RAW_FOURIER, dtype=np.float64)  # (3, H, 2)
    flat = _gram_schmidt_rows(raw.reshape(3, -1))  # [cos_1, sin_1, cos_2, ...]
    variance = 0.5 * np.sum(flat**2, axis=1)
    flat *= np.sqrt(ev / variance)[:, None]
    coeffs = flat.reshape(raw.shape)
    return PhaseTemplate(coeffs[..., 0], coeffs[..., 1])


def _rotation(matrix, name):
    """Validate a proper 3x3 rotation matrix."""
    r = _real_array(matrix, name)
    if r.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {r.shape}")
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
        raise ValueError(f"{name} must be a proper rotation (orthonormal, det +1)")
    r = r.copy()
    r.setflags(write=False)
    return r


def _check_frame(frame):
    if frame not in _FRAMES:
        raise ValueError(f"frame must be one of {_FRAMES}, got {frame!r}")


# --------------------------------------------------------------------------
# mitral annulus


@dataclass(frozen=True, eq=False)
class MitralMotion:
    """Mitral annulus centroid displacement, driven by a cardiac rhythm.

    ``d(t) = scale * template(phase(t))``, with ``phase`` the rhythm's
    (time-warped) cardiac phase. Zero mean over each cycle, C1 in time (the
    rhythm's phase is C1), harmonics up to 10 times the heart rate.

    Parameters
    ----------
    rhythm : CardiacRhythm
        The clock: heart rate, variability and premature beats.
    scale : float
        Amplitude factor (> 0); variances scale with ``scale**2``.
    scene_from_pc : array_like, shape (3, 3), optional
        Rotation taking PC-frame vectors to the scene frame (its columns are
        the PC axes in scene coordinates), used with ``frame="scene"``.
        Default: identity.
    eigenvalues_mm2 : sequence of 3 floats
        Variances of PC1..PC3 at ``scale = 1`` (default: the thesis').

    Attributes
    ----------
    template : PhaseTemplate
        The per-phase template (``scale`` applied).
    """

    rhythm: CardiacRhythm
    scale: float = 1.0
    scene_from_pc: np.ndarray | None = None
    eigenvalues_mm2: tuple = THESIS_EIGENVALUES_MM2
    template: PhaseTemplate = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.rhythm, CardiacRhythm):
            raise TypeError(f"rhythm must be a CardiacRhythm, got {type(self.rhythm).__name__}")
        scale = _real_scalar(self.scale, "scale", lo=0.0, lo_open=True)
        rot = np.eye(3) if self.scene_from_pc is None else self.scene_from_pc
        unit = mitral_template(self.eigenvalues_mm2)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "scene_from_pc", _rotation(rot, "scene_from_pc"))
        object.__setattr__(self, "eigenvalues_mm2", tuple(float(e) for e in self.eigenvalues_mm2))
        object.__setattr__(
            self, "template", PhaseTemplate(scale * unit.cos_mm, scale * unit.sin_mm)
        )

    def _to_frame(self, v_pc, frame):
        _check_frame(frame)
        return v_pc if frame == "pc" else v_pc @ self.scene_from_pc.T

    def phase_displacement_mm(self, phase, *, frame="pc"):
        """Displacement (mm) at cardiac phase(s), shape ``phase.shape + (3,)``.

        Parameters
        ----------
        phase : float or array_like, any shape
            Cardiac phase (period 1).
        frame : {"pc", "scene"}
            Output frame.
        """
        return self._to_frame(self.template.value(phase), frame)

    def displacement_mm(self, t_s, *, frame="pc"):
        """Displacement (mm) at time(s) ``t_s``, shape ``t_s.shape + (3,)``.

        Parameters
        ----------
        t_s : float or array_like, any shape
            Times (s) inside the rhythm's range.
        frame : {"pc", "scene"}
            Output frame: PC axes (column 0 = PC1) or ``scene_from_pc`` applied.
        """
        return self._to_frame(self.template.value(self.rhythm.phase(t_s)), frame)

    def velocity_mm_s(self, t_s, *, frame="pc"):
        """Velocity (mm/s), the analytic time derivative; shape ``t_s.shape + (3,)``.

        ``d'(phase) * dphase/dt``.
        """
        phase = self.rhythm.phase(t_s)
        rate = np.asarray(self.rhythm.phase_rate_per_s(t_s))
        v = self.template.derivative(phase, 1) * rate[..., None]
        return self._to_frame(v, frame)

    def acceleration_mm_s2(self, t_s, *, frame="pc"):
        """Acceleration (mm/s^2), analytic; shape ``t_s.shape + (3,)``.

        ``d''(phase) (dphase/dt)^2 + d'(phase) d2phase/dt2``; it jumps where the
        rhythm's time warp has a knot (R-peaks, ends of systole) unless the
        rate is a steady 60 bpm.
        """
        phase = self.rhythm.phase(t_s)
        rate = np.asarray(self.rhythm.phase_rate_per_s(t_s))[..., None]
        accel = np.asarray(self.rhythm.phase_accel_per_s2(t_s))[..., None]
        d1 = self.template.derivative(phase, 1)
        d2 = self.template.derivative(phase, 2)
        a = d2 * rate**2 + d1 * accel
        return self._to_frame(a, frame)


# --------------------------------------------------------------------------
# cam


@dataclass(frozen=True, eq=False)
class CamProfile:
    """The tank's 1-D cam follower: PC1 of the annulus motion along the cam axis.

    By default a motor turns the cam at a constant rate: phase
    ``= (t - t0_s) * bpm / 60 mod 1``, with no time warp (at rates other than
    60 bpm systole stretches with the cycle, as on the physical cam, unlike
    :class:`MitralMotion`). Given a ``rhythm`` instead, the cam follows the
    rhythm's (warped) phase.

    Parameters
    ----------
    bpm : float, optional
        Motor rate in cycles per minute, in [20, 200]; default 60. Do not
        combine with ``rhythm``.
    rhythm : CardiacRhythm, optional
        Drive the cam from this rhythm instead of at a constant rate.
    scale : float
        Amplitude factor (> 0); at 1 the position has variance 21.75 mm^2.
    t0_s : float
        Time of cam phase 0 (constant-rate mode only).
    eigenvalues_mm2 : sequence of 3 floats
        Passed to :func:`mitral_template`; only the first is used.
    """

    bpm: float | None = None
    rhythm: CardiacRhythm | None = field(default=None, kw_only=True)
    scale: float = field(default=1.0, kw_only=True)
    t0_s: float = field(default=0.0, kw_only=True)
    eigenvalues_mm2: tuple = field(default=THESIS_EIGENVALUES_MM2, kw_only=True)
    template: PhaseTemplate = field(init=False, repr=False)

    def __post_init__(self):
        if self.rhythm is not None:
            if not isinstance(self.rhythm, CardiacRhythm):
                raise TypeError(
                    f"rhythm must be a CardiacRhythm or None, got {type(self.rhythm).__name__}"
                )
            if self.bpm is not None:
                raise ValueError("pass either bpm or rhythm, not both")
        else:
            bpm = 60.0 if self.bpm is None else self.bpm
            object.__setattr__(self, "bpm", _real_scalar(bpm, "bpm", lo=20.0, hi=200.0))
        scale = _real_scalar(self.scale, "scale", lo=0.0, lo_open=True)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "t0_s", _real_scalar(self.t0_s, "t0_s"))
        pc1 = mitral_template(self.eigenvalues_mm2)
        object.__setattr__(
            self, "template", PhaseTemplate(scale * pc1.cos_mm[:1], scale * pc1.sin_mm[:1])
        )

    @property
    def stroke_mm(self):
        """Peak-to-peak travel of the follower (mm), on a 4096-point phase grid."""
        x = self.template.value(np.arange(4096) / 4096.0)[:, 0]
        return float(x.max() - x.min())

    def _phase_and_rates(self, t_s):
        """Phase, dphase/dt and d2phase/dt2 at ``t_s`` (arrays, shape of ``t_s``)."""
        if self.rhythm is not None:
            return (
                np.asarray(self.rhythm.phase(t_s)),
                np.asarray(self.rhythm.phase_rate_per_s(t_s)),
                np.asarray(self.rhythm.phase_accel_per_s2(t_s)),
            )
        t = _real_array(t_s, "t_s")
        rate = self.bpm / 60.0
        phase = np.mod((t - self.t0_s) * rate, 1.0)
        return phase, np.full(t.shape, rate), np.zeros(t.shape)

    def phase(self, t_s):
        """Cam phase in [0, 1) at ``t_s``; shape of ``t_s``."""
        return self._phase_and_rates(t_s)[0][()]

    def position_mm(self, t_s):
        """Follower position along the cam axis (mm, zero mean); shape of ``t_s``."""
        phase, _, _ = self._phase_and_rates(t_s)
        return self.template.value(phase)[..., 0][()]

    def velocity_mm_s(self, t_s):
        """Follower velocity (mm/s), analytic; shape of ``t_s``."""
        phase, rate, _ = self._phase_and_rates(t_s)
        return (self.template.derivative(phase, 1)[..., 0] * rate)[()]

    def acceleration_mm_s2(self, t_s):
        """Follower acceleration (mm/s^2), analytic; shape of ``t_s``."""
        phase, rate, accel = self._phase_and_rates(t_s)
        d1 = self.template.derivative(phase, 1)[..., 0]
        d2 = self.template.derivative(phase, 2)[..., 0]
        return (d2 * rate**2 + d1 * accel)[()]
