"""6-DOF instrument tracking: Radon axis search, NCC gate, shaft extent and passive markers (thesis ch. 3).

Pipeline for one volume (``detect``: whole volume; ``update``: around the last pose):

1. **Axis.** Find the brightest line segment (Eq. 3.11): the shaft's leading
   surface. ``detect`` scores bright positions of a 2x-pooled volume against
   a hemisphere of directions in two passes (20 then 10 degrees), ranks them
   by ridge contrast (a shaft is bright, the lines beside it are not; a
   tissue plate is bright beside itself too), keeps several distinct
   candidates (non-maximum suppression) and refines each coarse to fine.
   ``update`` searches a window around the last segment (the thesis' +-5
   voxels, +-10 degrees, widened to +-3.6 mm, +-12 degrees), coarse to fine;
   the segment covers the shaft's visible part from the tip (not the field
   beyond its edge). When that yields no pose, a wider local search (+-7 mm,
   +-20 degrees, candidates ranked by ridge contrast, a pose only with its
   markers identified) runs before the whole volume is searched again: a
   shaft on the beating mitral annulus moves up to ~5 mm and ~10 degrees
   between volumes, twice that when a volume is skipped. A robust
   least-squares line through ridge centres (the leading surface: the
   nearest strong peak to the probe) along the whole visible shaft then gives
   sub-voxel, sub-degree accuracy, iterated while tracking until it settles.
2. **Gate.** The median projection of the volume along the candidate (its
   cross section) must match the shaft template by NCC (Eq. 3.12) >=
   ``ncc_threshold`` (thesis: 0.85) to detect, ``track_ncc_threshold`` inside
   the tracking window (hysteresis), and the line must be a ridge
   (``min_contrast``): a bright tissue slab, an empty or pure-noise volume,
   or a beating heart without an instrument yields no pose. Both gates look
   at the visible shaft (up to one segment from the tip).
3. **Extent.** The ridge profile along the line gives the shaft's visible
   extent: the end inside the volume is the tip (fallback when markers are
   not seen), the end at the volume boundary is the handle side, fixing
   ``direction``; a shaft must enter the field and be long enough (while
   tracking a shorter one, leaving the field, if its markers are found).
   Bridged stretches (tissue crossing the shaft, dark gaps) count only if the
   ridge resumes for long enough after them.
4. **Markers.** On a slice through the axis, NCC template matching finds the
   rings and the helix; the triple must fit the model's spacing, the extent
   and the previous frame (tip within the distance the shaft can slide, roll
   within 20 degrees); tip = ring 1 - 3 mm, roll from the helix position.
   While tracking, two markers with the helix where the previous roll puts
   it, or a fainter triple, may stand in when tissue hides one; without
   markers the previous tip is kept where the visible tip is hidden.

The axis is the surface line moved by the shaft radius away from the probe.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from echoguide import geometry
from echoguide.markers import MarkerLayout
from echoguide.track import _search_kernels as _sk
from echoguide.track import markers as mk
from echoguide.track.cross_section import (cross_section_basis, cross_section_grid, ridge_ratio, shaft_template,
                                           shaft_template_bank)
from echoguide.track.field import cross_section_frame, field_of_view, toward_probe
from echoguide.track.intensity import tracking_voxels
from echoguide.track.psf import estimate_dynamic_range_db, estimate_psf
from echoguide.track.radon import BACKENDS, RadonSampler, check_tracking_volume
from echoguide.track.search import (Line, _inside_fraction, _norm, coarse_candidates, exhaustive_grid_search,
                                    fit_ridge_line, local_candidates, refine_line, ridge_contrast)
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["InstrumentModel", "InstrumentPose", "InstrumentTracker", "SearchWindow", "SEARCHES", "GATES"]

SEARCHES = ("coarse-to-fine", "exhaustive")
GATES = ("adaptive", "thesis")


#: a visible tip end closer than this to the field's edge (mm) is not told from one cut by the edge:
#: the extent's box filter (1.5 mm) and a sample either side
_TIP_IN_FIELD_MM = 2.0


@dataclass(frozen=True)
class InstrumentModel:
    """What the tracker knows a priori about the instrument.

    Parameters
    ----------
    diameter_mm : shaft diameter.
    markers : passive marker layout, or None (axis and extent only; roll unknown).
    segment_length_mm : length L of the Radon segment (Eq. 3.9).
    ncc_threshold : cross-section NCC gate (thesis: 0.85), the best NCC over the gate's templates.
    gate : ``"adaptive"`` (default) or ``"thesis"``. The thesis' gate compares the cross
        section with one fixed template (a diffuse rim blurred by a 0.5 x 0.9 mm PSF, shown
        over 25 dB: a choice that suits echoguide's own simulator, not other scanners). The
        adaptive gate fits the template to the data: it takes the best NCC over a bank of
        rims blurred by every PSF and shown over every display range of a physically plausible
        family (:func:`~echoguide.track.cross_section.shaft_template_bank`), a generalised
        likelihood-ratio test in which the scanner's PSF and dynamic range are nuisance
        parameters estimated from the candidate itself.
    psf_sigma_mm, dynamic_range_db : explicit overrides for users who know their scanner:
        ``(axial, lateral)`` Gaussian PSF sigmas (mm) and the display's dynamic range (dB);
        the adaptive bank then holds only those.
    min_ridge_ratio : a shaft is a ridge: its line's mean intensity minus the brightest
        parallel line one radius + 2 mm beside it must reach this fraction of the line's
        height above the volume's median (noise, empty volumes and tissue plates are not
        ridges). A ratio, so the same for any gain, dynamic range or grey-level scale.
    min_ridge_fraction : the same test relative to the ridge an ideal shaft makes through the gate's
        best template (its PSF and display range): the measured ratio must reach this fraction of it
        (a wide PSF makes a true shaft less of a ridge; a streak on a plate is less still). Detection
        only: a shaft followed from the previous volume keeps ``min_ridge_ratio``.
    psf_band : the adaptive gate's templates are those whose PSF lies within this factor of the PSF
        measured from the volume's own speckle (:func:`~echoguide.track.psf.estimate_psf`), projected
        on the candidate's cross-section; the whole bank where the volume has too little speckle.
    wide_psf_mm : where the measured lateral PSF sigma across the shaft exceeds this (mm), the PSF is
        wide: the axis direction comes from a weighted fit through the shaft's whole ribbon rather than
        from the ridge centres of its cross-sections (``InstrumentTracker._ribbon_direction``), and the
        blur's bloom past the ends (``InstrumentTracker._half_amplitude_blooms``, also where no PSF could be
        measured) is taken off the visible extent: off the tip found without markers, and off the length a
        detection needs; of the candidates on one shaft, the one with the longest visible extent gives the
        pose (``_longest_on_the_line``). None: never.
    min_contrast : optional absolute floor on that difference, in the volume's grey levels
        (None: no absolute floor).
    template_pixel_mm, template_margin_mm : cross-section image sampling (None: 0.3 mm and
        2.5 mm for the thesis gate, 0.4 mm and 6 mm for the adaptive one).
    marker_ncc_threshold : minimum NCC of a marker candidate on the axis slice.
    min_beam_angle_deg : a detected line must make at least this angle with the beam: a shaft along the
        beam shows the probe only its end (its side surface is at grazing incidence, where a diffuse
        coating's echo falls as sqrt(cos) and a metal's specular echo goes elsewhere), so such a line is
        the edge of tissue or a column of speckle, not a shaft (detection only; None: any angle).
    marker_profile_prominence : when the NCC template finds no marker triple, the leading surface's
        brightness profile along the shaft is searched for peaks of at least this prominence (a fraction
        of the profile's range above its median), which must fit the layout as the template's do
        (:meth:`InstrumentTracker._profile_markers`). None: the template only (the thesis).
    track_marker_ncc_threshold : while tracking, when no triple or pair is found at
        ``marker_ncc_threshold``, a full triple of fainter peaks down to this NCC is accepted
        if it agrees with the previous frame's tip and roll (tissue touching the shaft
        dims the markers).
    roll_from : ``"distance"`` (default) or ``"ratio"`` (the thesis' x2 / x1); see
        :func:`echoguide.track.markers.assign_markers`.
    min_visible_length_mm : shortest visible shaft accepted (an instrument enters the
        field from outside; shorter bright lines, such as a target string, are rejected).
    extent_gap_mm : longest dark interruption of the shaft's ridge bridged when following it.
    extent_bridge_mm : longest bright-but-not-ridge stretch bridged (where the shaft crosses
        a wall or runs beside a leaflet, the tissue beside it is as bright as the shaft).
    marker_search_back_mm : how far before the visible-extent tip markers are searched
        (tissue beside the shaft near its tip can hide the ridge but not the markers).
    max_handle_gap_mm : the shaft's visible echo must reach within this of the volume's
        boundary on the handle side (an instrument enters the field from outside), unless its markers
        are identified (a shaft's far part can fade below the display's floor before the edge), or, when
        detecting, the shaft is long (``min_gapped_length_mm``).
    min_gapped_length_mm : a detection's last pass (when no candidate passes the above) accepts a shaft
        whose far end lies inside the field, without markers, where its visible echo (less the blur's
        bloom at both ends) is at least this long. A shaft's far part leaves the imaged region before
        the voxel box's edge where the receive aperture's f-number or the transmit's angular spread no
        longer reach (a box corner of a matrix array's diverging wave), and nothing says so in the
        voxels (water is 0 on both sides of that edge); what lies wholly inside the field and passes
        the gates is shorter: a target string (the thesis' X has 14 mm strings; the servo tank's X shows
        20.5 mm through its blur). Default: the thesis' segment length, 30 mm. None: never (the handle end
        must reach the field's edge, or the markers be identified). Not while tracking.
    track_ncc_threshold : NCC gate while tracking, i.e. for a candidate found in the window
        around the previous pose (hysteresis: continuity is evidence too; a leaflet lying
        along the shaft can pull a true instrument's NCC below the detection gate).
    track_min_visible_length_mm : shortest visible shaft accepted while tracking (a shaft
        followed from the previous frame may leave the field: at the deep phase of the beat
        only 17-20 mm of the heart rig's shaft lies inside the 80 mm field; measured over
        the closed-loop heart, true shafts showed >= 16.7 mm). Shorter than
        ``min_visible_length_mm`` only with the markers identified.
    track_recover_mm, track_recover_deg : when the thesis' window around the previous
        segment yields no pose, a wider local search (offsets across the line up to
        ``track_recover_mm``, tilts up to ``track_recover_deg``, ranked by ridge contrast)
        runs before the whole volume is searched again (a beating heart moves the shaft
        up to ~5 mm and ~10 degrees between volumes at 25 Hz, twice that when a volume is
        skipped).
    extent_resume_mm : after a bridged stretch (dark gap or bright tissue), the ridge must
        resume for this long to count as the shaft again (a leaflet crossing the line just
        beyond the tip is a ridge for only a millimetre or two).
    detect_candidates : distinct coarse lines refined and gated per detection.
    memory_s : how long after a loss the last pose still guides re-detection (orientation,
        tip continuity, marker checks).
    max_tip_jump_mm : when tracking without markers, an along-axis tip jump larger than
        this from the previous frame is not believed; the previous tip is kept on the new axis.
    max_tip_speed_mm_s : how fast the instrument may slide along its axis: a marker triple
        must lie within ``max_tip_jump_mm + max_tip_speed_mm_s * dt`` of the previous
        frame's tip (a robot holding the tip on the beating mitral annulus moves it up to
        ~6 mm along the shaft between volumes at 25 Hz).
    """

    diameter_mm: float = 5.2
    markers: MarkerLayout | None = None
    segment_length_mm: float = 30.0
    ncc_threshold: float = 0.85
    min_ridge_ratio: float = 0.2
    min_ridge_fraction: float = 0.6
    psf_band: float = 1.6
    wide_psf_mm: float | None = 1.2
    min_contrast: float | None = None
    template_pixel_mm: float | None = None
    template_margin_mm: float | None = None
    min_beam_angle_deg: float | None = 20.0
    marker_ncc_threshold: float = 0.5
    marker_profile_prominence: float | None = 0.1
    track_marker_ncc_threshold: float = 0.35
    roll_from: str = "distance"
    min_visible_length_mm: float = 20.0
    extent_gap_mm: float = 4.0
    extent_bridge_mm: float = 15.0
    marker_search_back_mm: float = 25.0
    max_tip_jump_mm: float = 4.0
    max_tip_speed_mm_s: float = 150.0
    max_handle_gap_mm: float = 5.0
    min_gapped_length_mm: float | None = 30.0
    track_ncc_threshold: float = 0.75
    track_min_visible_length_mm: float = 15.0
    track_recover_mm: float = 7.0
    track_recover_deg: float = 20.0
    extent_resume_mm: float = 3.0
    detect_candidates: int = 14
    memory_s: float = 1.0
    gate: str = "adaptive"
    psf_sigma_mm: tuple | None = None
    dynamic_range_db: float | None = None
    # derived from the fields above in __post_init__: left out of ==, so that two models built alike are equal
    templates: np.ndarray = field(init=False, repr=False, compare=False)
    template_params: tuple = field(init=False, repr=False, compare=False)
    template_ridge: np.ndarray = field(init=False, repr=False, compare=False)
    _template_sigmas: np.ndarray = field(init=False, repr=False, compare=False)
    template_mask: np.ndarray = field(init=False, repr=False, compare=False)
    _gate: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (0.5 <= self.diameter_mm <= 15):
            raise ValueError(f"diameter_mm must be in [0.5, 15], got {self.diameter_mm}")
        if not (5 <= self.segment_length_mm <= 100):
            raise ValueError(f"segment_length_mm must be in [5, 100], got {self.segment_length_mm}")
        if not (0 < self.ncc_threshold < 1):
            raise ValueError(f"ncc_threshold must be in (0, 1), got {self.ncc_threshold}")
        if self.markers is not None and not isinstance(self.markers, MarkerLayout):
            raise TypeError("markers must be a MarkerLayout or None")
        if self.gate not in GATES:
            raise ValueError(f"gate must be one of {GATES}, got {self.gate!r}")
        if not (0.0 <= self.min_ridge_ratio < 1.0):
            raise ValueError(f"min_ridge_ratio must be in [0, 1), got {self.min_ridge_ratio}")
        if self.psf_sigma_mm is not None:
            su, sw = (float(v) for v in self.psf_sigma_mm)
            if not (0.05 <= su <= 5 and 0.05 <= sw <= 10):
                raise ValueError(f"psf_sigma_mm must be (axial, lateral) sigmas in mm, got {self.psf_sigma_mm}")
        if self.min_gapped_length_mm is not None and not (0 < self.min_gapped_length_mm < math.inf):
            raise ValueError(f"min_gapped_length_mm must be None or a positive length (mm), "
                             f"got {self.min_gapped_length_mm}")
        if self.dynamic_range_db is not None and not (10 <= self.dynamic_range_db <= 120):
            raise ValueError(f"dynamic_range_db must be in [10, 120], got {self.dynamic_range_db}")
        r, hw, px = self.radius_mm, self.half_width_mm, self.pixel_mm
        if self.gate == "thesis":
            # thesis section 3.2.2: one fixed template, NCC > 0.85
            templates = shaft_template(r, hw, px)[None]
            params = ((0.5, 0.9, 25.0, None),)
        else:
            kw = {}
            if self.psf_sigma_mm is not None:
                kw["axial_sigmas_mm"], kw["lateral_sigmas_mm"] = ((float(v),) for v in self.psf_sigma_mm)
            if self.dynamic_range_db is not None:
                kw["dynamic_ranges_db"] = (float(self.dynamic_range_db),)
            templates, params = shaft_template_bank(r, hw, px, **kw)
        object.__setattr__(self, "templates", templates)
        object.__setattr__(self, "template_params", params)
        # how much of a ridge an ideal shaft is, shown through each template's PSF and range
        object.__setattr__(self, "template_ridge", np.array(
            [ridge_ratio(r, su, sw, dr, lobe, _Psf(su, sw, dr).side_offset_mm(r)) for su, sw, dr, lobe in params]))
        object.__setattr__(self, "_template_sigmas", np.array([(su, sw) for su, sw, _, _ in params]))
        a, b = cross_section_grid(hw, px)
        # Compare only the probe-facing half: what lies behind the rim (acoustic shadow, or the
        # comet tail of metal) depends on the material and on the tissue behind the shaft.
        object.__setattr__(self, "template_mask", a >= -0.3 * r)
        # The gate's cross-section pixels (only the compared ones are sampled) and the bank,
        # masked, zero-mean, unit norm: Eq. 3.12 is then one dot product per template.
        mask = self.template_mask
        bank = templates[:, mask] - templates[:, mask].mean(axis=1, keepdims=True)
        bank /= np.linalg.norm(bank, axis=1, keepdims=True)
        object.__setattr__(self, "_gate", (a[mask] - r, b[mask], np.ascontiguousarray(bank)))

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2

    @property
    def pixel_mm(self) -> float:
        """Cross-section pixel (mm): the configured one, else 0.3 (thesis gate) or 0.4 (adaptive)."""
        if self.template_pixel_mm is not None:
            return float(self.template_pixel_mm)
        return 0.3 if self.gate == "thesis" else 0.4

    @property
    def half_width_mm(self) -> float:
        """Half width of the cross-section window: radius + margin (2.5 mm thesis gate, 6 mm adaptive: wide
        enough that a shaft blurred by a 3.6 mm lateral PSF still falls off inside it, as a plate does not)."""
        if self.template_margin_mm is not None:
            return self.radius_mm + float(self.template_margin_mm)
        return self.radius_mm + (2.5 if self.gate == "thesis" else 6.0)

    @classmethod
    def from_instrument(cls, instrument, **kw) -> "InstrumentModel":
        """Model of an instrument: its diameter and markers, other settings from ``kw`` or the defaults.

        ``instrument``: anything with ``diameter_mm`` and ``markers`` (a
        :class:`~echoguide.markers.MarkerLayout` or None): an instrument description file's
        (:func:`echoguide.instruments.load_instrument`) or a simulator
        :class:`~echoguide.sim.Instrument`.
        """
        return cls(diameter_mm=instrument.diameter_mm, markers=instrument.markers, **kw)


@dataclass(frozen=True)
class InstrumentPose:
    """Tracked pose of the instrument in the us frame (fields None when ``status == "lost"``).

    ``direction`` is the unit shaft axis from the tip back toward the handle;
    ``us_from_instr`` has its origin at the tip and z along ``direction``
    (:func:`echoguide.geometry.frame_from_axis`); ``roll_rad`` is None when
    no marker triple was accepted (tip then from the shaft's visible extent,
    ``tip_source == "extent"``, or kept from the previous frame on the new
    axis when the extent jumps implausibly, ``"previous"``).
    ``axis_score`` is the line's ridge contrast (grey levels above the
    brightest parallel line beside it), ``ncc`` the cross-section gate value.
    """

    status: str
    timestamp_s: float
    tip_mm: np.ndarray | None = None
    direction: np.ndarray | None = None
    roll_rad: float | None = None
    us_from_instr: np.ndarray | None = None
    axis_score: float = 0.0
    ncc: float = 0.0
    markers: np.ndarray | None = None
    tip_source: str = "none"

    @property
    def found(self) -> bool:
        return self.status != "lost"


@dataclass(frozen=True)
class SearchWindow:
    """The segment an :class:`InstrumentTracker`'s next update searches around, and the box it reads.

    Attributes
    ----------
    center_mm, direction : (3,) ndarray
        Centre and unit direction of the tracker's previous Radon segment (the
        shaft's leading surface), us frame.
    length_mm : float
        Its length (the visible shaft from the tip, at most the model's segment length).
    margin_mm : float
        How far beyond the segment's ends, on each axis, the first local search
        reads: ``0.5 L tan(12 deg) + r + 6 mm`` (the +-12 degree tilt its hill
        climb may reach, the shaft's radius, and the ridge's flanks).
    """

    center_mm: np.ndarray
    direction: np.ndarray
    length_mm: float
    margin_mm: float

    def box_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """The axis-aligned us-frame box ``(lo, hi)``, mm, that the first local search reads."""
        half = 0.5 * self.length_mm * self.direction
        ends = np.stack([self.center_mm - half, self.center_mm + half])
        return ends.min(axis=0) - self.margin_mm, ends.max(axis=0) + self.margin_mm


@dataclass(frozen=True)
class _Background:
    """The volume's median grey level (a shaft's line must be brighter)."""

    median: float

    @classmethod
    def of(cls, voxels: np.ndarray, imaged: np.ndarray | None = None) -> "_Background":
        """``imaged``: bool mask of the imaged voxels of ``voxels[::4, ::4, ::4]`` (None: all)."""
        sub = voxels[::4, ::4, ::4]
        if imaged is not None:
            sub = sub[imaged]
        if sub.dtype != np.uint8:
            return cls(float(np.median(sub)))
        # np.median through the histogram (5x faster on uint8): mean of the two middle order statistics
        cum = np.cumsum(np.bincount(sub.ravel(), minlength=256))
        n = int(cum[-1])
        lo, hi = np.searchsorted(cum, [(n - 1) // 2, n // 2], side="right")
        return cls(0.5 * (float(lo) + float(hi)))


@dataclass(frozen=True)
class _Psf:
    """The imaging system's appearance of the shaft: measured from the speckle, or fitted by the gate.

    ``axial_mm``, ``lateral_mm``: Gaussian PSF sigmas along u (toward the probe) and w (across);
    ``range_db``: the display's dynamic range. They set how wide a ribbon the axis fit looks at and
    how far beside the shaft the ridge test looks (never narrower than for a sharp PSF).
    """

    axial_mm: float
    lateral_mm: float
    range_db: float

    def ribbon_half_width_mm(self, radius_mm: float) -> float:
        return radius_mm + max(1.5, 1.5 * self.lateral_mm)

    def side_offset_mm(self, radius_mm: float) -> float:
        return radius_mm + max(2.0, 2.0 * self.lateral_mm)


_SHARP_PSF = _Psf(0.5, 0.9, 25.0)  # the thesis template's


class _Candidate(NamedTuple):
    """A candidate that passed the gates (``InstrumentTracker._evaluate``).

    ``score``: ridge contrast x NCC; ``line``, ``length_mm``: the next frame's search segment (on the
    leading surface from the tip); ``pose_kw``: the pose's fields; ``psf``: the gate's fitted PSF;
    ``deblurred_mm``: the visible shaft's length less the bloom at its ends; ``surface_tip_mm``,
    ``visible_mm``: where the visible leading surface starts and how long it is; ``ribbon_mm``: the
    ribbon half width the axis fit looked at; ``wide``: the measured PSF is wide across the shaft;
    ``sigma_along_mm``: the measured PSF's sigma along it (0 unmeasured).
    """

    score: float
    line: Line
    length_mm: float
    pose_kw: dict
    psf: _Psf
    deblurred_mm: float
    surface_tip_mm: np.ndarray
    visible_mm: float
    ribbon_mm: float
    wide: bool
    sigma_along_mm: float


class InstrumentTracker:
    """Track an instrument from volume to volume.

    Parameters
    ----------
    model : InstrumentModel
    backend : {"numba", "numpy"}
    search : {"coarse-to-fine", "exhaustive"}
        ``exhaustive`` is the thesis' plain grid search (5 voxels / 10 degrees
        for detection, +-5 voxels / +-10 degrees for tracking) without
        refinement, kept as a baseline.

    ``reinit_count`` counts re-acquisitions by whole-volume detection after a
    loss, ``recover_count`` the updates found by the wider local search.
    """

    def __init__(self, model: InstrumentModel, *, backend: str = "numba", search: str = "coarse-to-fine") -> None:
        if not isinstance(model, InstrumentModel):
            raise TypeError(f"model must be an InstrumentModel, got {type(model).__name__}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if search not in SEARCHES:
            raise ValueError(f"search must be one of {SEARCHES}, got {search!r}")
        self.model = model
        self.backend = backend
        self.search = search
        self.reinit_count = 0
        self.recover_count = 0  # updates found by the wider local search (the thesis' window missed)
        self._ever_found = False
        self._recent: InstrumentPose | None = None  # last found pose, kept through losses
        self._line_hint: Line | None = None  # its Radon segment
        self._line: Line | None = None
        self._line_length_mm = model.segment_length_mm  # the search segment's length along self._line
        self._last: InstrumentPose | None = None
        self._psf: _Psf | None = None  # fitted by the gate on the last found pose (a stream's PSF is steady)
        self._field_cache = None  # (geometry key, FieldOfView, imaged mask of the background grid)
        self._speckle: tuple | None = None  # (geometry key, SpeckleSize or None): measured when detecting
        self._range_db: float | None = None  # the display's dynamic range from the speckle (dB), with _speckle
        self._bank_cache = None  # (allowed mask bytes, indices, rows) of the gate's template bank
        self._rejected: list[str] = []  # why the last candidates were rejected (debug logging)
        # _best_pose's pass: "edge" (the handle end reaches the field's edge), "markers" (a handle gap is
        # allowed with the markers identified) or "long" (a gap is allowed on a long shaft, detection only)
        self._gap_pass = "edge"

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget everything (the next ``update`` is a first acquisition)."""
        self._line = None
        self._line_length_mm = self.model.segment_length_mm
        self._last = None
        self._recent = None
        self._line_hint = None
        self._psf = None
        self._speckle = None
        self._range_db = None
        self._ever_found = False
        self.reinit_count = 0
        self.recover_count = 0

    @property
    def last_pose(self) -> InstrumentPose | None:
        return self._last

    def search_window(self) -> SearchWindow | None:
        """The window the next :meth:`update` searches first, or None (no previous pose: it detects).

        Baselines that track in a region of interest (ROI-RANSAC) can be run on
        the same window around the same previous pose.
        """
        if self._line is None:
            return None
        Ls = float(self._line_length_mm)
        margin = 0.5 * Ls * math.tan(math.radians(12.0)) + self.model.radius_mm + 6.0
        return SearchWindow(np.array(self._line.center_mm, dtype=float), np.array(self._line.direction, dtype=float),
                            Ls, float(margin))

    def detect(self, volume: Volume) -> InstrumentPose:
        """Search the whole volume. Status ``"tracking"`` if found, else ``"lost"``."""
        sampler, bg = self._prepare(volume)
        pose = self._detect(sampler, bg, volume.timestamp_s, status="tracking")
        self._remember(pose)
        return pose

    def update(self, volume: Volume) -> InstrumentPose:
        """Search around the last pose; detect again when lost.

        A re-acquisition after a loss has status ``"reinitialized"`` and counts in
        ``reinit_count``; the very first acquisition is plain ``"tracking"``.
        """
        sampler, bg = self._prepare(volume)
        if self._line is not None:
            pose = self._track(sampler, bg, volume.timestamp_s)
            if pose.found:
                self._remember(pose)
                return pose
        first = not self._ever_found
        recent = self._recent
        if recent is not None and abs(volume.timestamp_s - recent.timestamp_s) > self.model.memory_s:
            recent = None
        pose = self._detect(sampler, bg, volume.timestamp_s, status="tracking" if first else "reinitialized",
                            prev=recent)
        if pose.found and not first:
            self.reinit_count += 1
        self._remember(pose)
        return pose

    # ----------------------------------------------------------------- stages
    def _prepare(self, volume: Volume):
        check_tracking_volume(volume)
        vox = tracking_voxels(volume)  # other scalar types on the uint8 display scale
        sampler = RadonSampler(volume, backend=self.backend, _voxels=vox, _ijk_from_us=volume.ijk_from_us)
        fov, imaged = self._field(volume)
        sampler.field_of_view = fov
        return sampler, _Background.of(vox, imaged)

    def _field(self, volume: Volume):
        """The volume's field of view (inferred once per stream geometry when the source does not say) and
        the imaged voxels of the background's subsampled grid (None: all)."""
        key = (volume.voxels.shape, volume.us_from_ijk.tobytes(), volume.field_of_view)
        if self._field_cache is None or self._field_cache[0] != key:
            fov = field_of_view(volume)
            imaged = None
            if fov.half_angles_deg is not None:
                nz, ny, nx = volume.voxels.shape
                k, j, i = np.meshgrid(np.arange(0, nz, 4), np.arange(0, ny, 4), np.arange(0, nx, 4), indexing="ij")
                imaged = fov.contains(volume.us_from_ijk_points(np.stack([i, j, k], axis=-1).astype(float)))
            self._field_cache = (key, fov, imaged)
        return self._field_cache[1], self._field_cache[2]

    def _remember(self, pose: InstrumentPose) -> None:
        if pose.found:
            self._last = pose
            self._recent = pose
            self._line_hint = self._line
            self._ever_found = True
        else:
            self._line = None
            self._last = None

    def _measure_speckle(self, sampler: RadonSampler) -> None:
        """The PSF and the display's dynamic range from the volume's speckle, once per stream geometry (the
        scanner's PSF and display are steady)."""
        vol = sampler.volume
        key = (vol.voxels.shape, vol.us_from_ijk.tobytes())
        if self.model.gate == "thesis" or (self._speckle is not None and self._speckle[0] == key):
            return
        fov = sampler.field_of_view
        imaged = None
        if fov.half_angles_deg is not None:
            nz, ny, nx = vol.voxels.shape
            k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
            imaged = fov.contains(vol.us_from_ijk_points(np.stack([i, j, k], axis=-1).astype(float)))
        self._speckle = (key, estimate_psf(sampler.voxels, vol.spacing_mm, imaged=imaged))
        self._range_db = estimate_dynamic_range_db(sampler.voxels, vol.spacing_mm, imaged=imaged)

    def _allowed_templates(self, u, w) -> np.ndarray | None:
        """Templates whose PSF fits the measured speckle on this cross-section (None: all)."""
        m = self.model
        speckle = None if self._speckle is None else self._speckle[1]
        if speckle is None or m.psf_sigma_mm is not None or len(m.template_params) == 1:
            return None
        want = np.array([speckle.along(u), speckle.along(w)])
        ratio = m._template_sigmas / want[None]
        ok = np.all((ratio >= 1.0 / m.psf_band) & (ratio <= m.psf_band), axis=1)
        return ok if ok.any() else None

    def _detect(self, sampler: RadonSampler, bg: _Background, t_s: float, status: str,
                prev: InstrumentPose | None = None) -> InstrumentPose:
        """Whole-volume search; ``prev`` (a pose found shortly before a loss) orients the
        shaft and anchors the tip and marker checks, as when tracking."""
        self._measure_speckle(sampler)
        L = self.model.segment_length_mm
        if self.search == "exhaustive":
            candidates = [exhaustive_grid_search(sampler, L)]
        else:
            coarse = coarse_candidates(sampler, L, max_keep=self.model.detect_candidates, phases=2)
            if prev is not None and self._line_hint is not None:
                coarse.append(self._line_hint)  # where the shaft was just before the loss
            candidates = [refine_line(sampler, c, L, self._detect_levels) for c in coarse]
        return self._best_pose(sampler, bg, candidates, t_s, status, prev=prev)

    def _track(self, sampler: RadonSampler, bg: _Background, t_s: float) -> InstrumentPose:
        m = self.model
        L = m.segment_length_mm
        prev = self._line
        track = {"ncc_threshold": m.track_ncc_threshold, "min_length_mm": m.track_min_visible_length_mm,
                 "local": True}
        if self.search == "exhaustive":
            cand = exhaustive_grid_search(sampler, L, spatial_step_voxels=1, angular_step_deg=2.0,
                                          center_mm=prev.center_mm, window_voxels=5, window_deg=10.0,
                                          direction=prev.direction)
            return self._best_pose(sampler, bg, [cand], t_s, "tracking", prev=self._last, **track)
        # The search segment covers the shaft from the tip, clipped to its visible part: samples
        # beyond the field's edge read 0 and would tilt the segment into the field.
        Ls = self._line_length_mm
        # Pool only around the last segment (+-window and margin): the coarse level of the
        # tracking window needs nothing else, and pooling the whole volume costs ~1.5 ms.
        sampler.restrict_coarse(*self.search_window().box_mm())
        cand = refine_line(sampler, Line(prev.center_mm, prev.direction, -math.inf), Ls, self._track_levels)
        pose = self._best_pose(sampler, bg, [cand], t_s, "tracking", prev=self._last, **track)
        if pose.found:
            return pose
        # Second local attempt, before the whole volume: a wider window, several candidates
        # ranked by ridge contrast (the shaft moved farther than the thesis' window, or bright
        # tissue beside it pulled the hill climb off).
        tilt = math.radians(m.track_recover_deg)
        self._restrict(sampler, prev, Ls, m.track_recover_mm + 0.5 * Ls * math.sin(tilt) + m.radius_mm + 4.0)
        cands = local_candidates(sampler, prev, Ls, offset_mm=m.track_recover_mm, tilt_deg=m.track_recover_deg,
                                 ridge_offset_mm=m.radius_mm + 2.0)
        cands = [refine_line(sampler, c, Ls, self._recover_levels) for c in cands]
        # The wider window reaches tissue the thesis' window does not: a pose found there must show
        # the instrument's own signature, its markers (or, without markers, pass the detection gates).
        recover = {**track, "require_markers": True} if m.markers is not None else {"local": True}
        pose = self._best_pose(sampler, bg, cands, t_s, "tracking", prev=self._last, **recover)
        if pose.found:
            self.recover_count += 1
        else:
            logger.debug("local tracking failed at t=%.3f s: %s", t_s, self._rejected)
        return pose

    def _restrict(self, sampler: RadonSampler, line: Line, length_mm: float, margin_mm: float) -> None:
        ends = np.stack([line.center_mm - 0.5 * length_mm * line.direction,
                         line.center_mm + 0.5 * length_mm * line.direction])
        sampler.restrict_coarse(ends.min(axis=0) - margin_mm, ends.max(axis=0) + margin_mm)

    _detect_levels = ((1.2, 5.0, 2, True), (0.5, 1.5, 1, False), (0.25, 0.75, 1, False), (0.12, 0.35, 1, False))
    # +-3.6 mm / +-12 degrees on the pooled volume (the thesis' window is +-5 voxels, +-10 degrees;
    # a shaft on the beating annulus moves up to ~5 mm / 10 degrees between volumes), then fine.
    _track_levels = ((1.8, 6.0, 2, True), (0.6, 2.0, 1, True), (0.5, 1.5, 1, False), (0.25, 0.75, 1, False),
                     (0.12, 0.35, 1, False))
    # after local_candidates' 1.2 mm / 4 degree grid
    _recover_levels = ((0.6, 2.0, 1, True), (0.5, 1.5, 1, False), (0.25, 0.75, 1, False), (0.12, 0.35, 1, False))

    def _best_pose(self, sampler, bg, candidates, t_s, status, prev, ncc_threshold=None,
                   min_length_mm=None, require_markers: bool = False, local: bool = False) -> InstrumentPose:
        best = None
        accepted = []
        self._rejected = []
        # Later passes, only when the earlier ones find nothing: a visible shaft that ends short of the
        # field's edge (its far part faded) is accepted with its markers identified (a model with markers),
        # and, when detecting, where it is longer than min_gapped_length_mm (_evaluate).
        passes = ("edge",) + (("markers",) if self.model.markers is not None else ())
        if not local and self.model.min_gapped_length_mm is not None:
            passes += ("long",)
        for gap_pass in passes:
            self._gap_pass = gap_pass
            gapped = []  # the candidates a handle gap rejected: the only ones a later pass can judge otherwise
            try:
                for line in candidates:
                    seen = len(self._rejected)
                    ev = self._evaluate(sampler, bg, line, prev,
                                        self.model.ncc_threshold if ncc_threshold is None else ncc_threshold,
                                        self.model.min_visible_length_mm if min_length_mm is None else min_length_mm,
                                        t_s, require_markers, local)
                    if ev is not None:
                        accepted.append(ev)
                    if ev is not None and (best is None or ev.score > best.score):
                        best = ev
                    if ev is None and any(r.startswith("handle gap") for r in self._rejected[seen:]):
                        gapped.append(line)
            finally:
                self._gap_pass = "edge"
            if best is not None:
                break
            # (the pass only changes the two handle-gap checks: a candidate that met neither is judged the same)
            candidates = gapped
        if best is None:
            return InstrumentPose("lost", float(t_s))
        best = _longest_on_the_line(best, accepted)
        line, length, pose_kw, psf = best.line, best.length_mm, best.pose_kw, best.psf
        self._line = line
        self._line_length_mm = length
        self._psf = psf
        return InstrumentPose(status=status, timestamp_s=float(t_s), **pose_kw)

    def _reject(self, why: str) -> None:
        """Note why a candidate is rejected (debug log); ``return self._reject(...)`` returns None."""
        self._rejected.append(why)

    def _evaluate(self, sampler: RadonSampler, bg: _Background, line: Line, prev: InstrumentPose | None,
                  ncc_threshold: float, min_length_mm: float, t_s: float, require_markers: bool = False,
                  local: bool = False):
        """Gate a candidate and turn it into a :class:`_Candidate` (its pose fields and more); None if rejected.

        ``local``: the candidate comes from the search around the previous segment (tracking), so
        the markers may be matched with the previous frame's tip and roll as priors (pairs, fainter
        triples, a visible tip that runs into tissue); a whole-volume candidate gets none of that.
        """
        m = self.model
        if not np.isfinite(line.value) or line.value <= bg.median:
            return self._reject("dark")
        d = line.direction / _norm(line.direction)
        if prev is not None and prev.direction is not None and np.dot(d, prev.direction) < 0:
            d = -d
        c = line.center_mm
        psf = self._candidate_psf(sampler, c, d, local)
        r = m.radius_mm
        ribbon, side = psf.ribbon_half_width_mm(r), psf.side_offset_mm(r)
        ext = self._extent(sampler, bg, c, d, prev, side_mm=side)
        if ext is None or ext[1] - ext[0] < min_length_mm:
            # The search's segment may be a degree or two off a shaft that is only partly in view
            # (so the ridge seems to end early): fit the ridge along the segment, then look again.
            fit = fit_ridge_line(sampler, c, d, -0.5 * m.segment_length_mm, 0.5 * m.segment_length_mm,
                                 half_width_mm=ribbon, iterations=2)
            if fit is None:
                return self._reject("extent" if ext is None else "short")
            c, d = fit.center_mm, fit.direction if np.dot(fit.direction, d) > 0 else -fit.direction
            ext = self._extent(sampler, bg, c, d, prev, side_mm=side)
            if ext is None:
                return self._reject("extent")
        tip_s, end_s, d, firm_s, handle_gap, tip_gap = ext
        if end_s - tip_s < min_length_mm:
            return self._reject("short")  # too short for a shaft entering the field (e.g. a target string)
        # Sub-voxel / sub-degree axis from the ridge of the whole visible shaft (up to 60 mm).
        # When tracking, iterate until the line turns by less than 0.3 degrees (usually once: the
        # search started from last frame's accurate axis; a shaft that moved far needs up to four).
        # On each cross-section the ridge is the leading surface: the strong peak nearest the probe, not
        # a metal shaft's reverberation a chord length deeper (or tissue below it).
        fit_from, fit_to = tip_s + 1.5, min(end_s, tip_s + 60.0)
        fit = fit_ridge_line(sampler, c, d, fit_from, fit_to, half_width_mm=ribbon,
                             leading_peak=0.7,
                             **({"iterations": 4, "tol_deg": 0.3} if prev is not None else {"iterations": 2}))
        def ribbon_refit(c_, d_, t_, e_):
            # through a wide PSF, the direction of the whole ribbon, pivoting at the visible shaft's middle
            turned = self._ribbon_direction(sampler, c_, d_, t_, e_)
            return None if turned is None else (c_ + 0.5 * (t_ + min(e_, t_ + 60.0)) * d_, turned)

        refits = [] if fit is None else [("fit", lambda *_: (fit.center_mm, fit.direction)), ("ribbon fit", ribbon_refit)]
        for name, refit in refits:
            new = refit(c, d, tip_s, end_s)
            if new is None:
                continue
            c, d = new
            ext = self._extent(sampler, bg, c, d, prev, keep_orientation=True, side_mm=side)
            if ext is None:
                return self._reject(f"extent after {name}")
            tip_s, end_s, d, firm_s, handle_gap, tip_gap = ext
            if end_s - tip_s < min_length_mm:
                return self._reject(f"short after {name}")
        # the refined line and its visible shaft, before a marker flip below may re-base them
        refined = (c, d, tip_s, end_s)
        surface_tip = c + tip_s * d
        if not local and m.min_beam_angle_deg is not None:
            mid = surface_tip + 0.5 * min(end_s - tip_s, m.segment_length_mm) * d
            fov_ = sampler.field_of_view
            beam = np.array([0.0, 0.0, 1.0]) if fov_.kind == "linear" else np.asarray(fov_.beam_directions(mid), float)
            cosang = abs(float(beam @ d)) / max(float(np.linalg.norm(beam)), 1e-12)
            if cosang > math.cos(math.radians(m.min_beam_angle_deg)):
                return self._reject("along the beam")
        # The gates look at the visible shaft (up to one segment): the field's edge is not dark tissue.
        length = float(min(m.segment_length_mm, end_s - tip_s))
        centre = surface_tip + 0.5 * length * d
        value = float(sampler.segment_means(centre[None], d[None], length)[0])
        fov = sampler.field_of_view
        u, w = cross_section_frame(fov, centre, d)  # u: back along the beam there, perpendicular to the shaft
        allowed = self._allowed_templates(u, w)
        # The gate looks at up to three overlapping windows along the visible shaft and keeps the
        # best: tissue lying along part of it (an open leaflet) must not hide the whole instrument.
        spare = max(end_s - tip_s - m.segment_length_mm, 0.0)  # visible length beyond one window
        starts = np.linspace(0.0, spare, 1 if spare == 0 else min(3, 1 + math.ceil(spare / (0.5 * m.segment_length_mm))))
        score, best = -1.0, 0
        for s0 in starts:
            sc, k = self._cross_section_ncc(sampler, centre + s0 * d, d, u, w, length, allowed)
            if sc > score:
                score, best = sc, k
            if score >= ncc_threshold:
                break
        if score < ncc_threshold:
            return self._reject(f"ncc {score:.2f}")
        su, sw, dr, _lobe = m.template_params[best]
        side = self._candidate_psf(sampler, centre, d, local).side_offset_mm(m.radius_mm)
        contrast = float(ridge_contrast(sampler, centre[None], d[None], np.array([value]), length,
                                        offset_mm=side, behind=False, bases=(u[None], w[None]), field_only=not local)[0])
        # A ridge: the parallel lines beside the shaft are darker than it, by a fraction of the line's own
        # height above the volume's median (invariant to gain, dynamic range and grey-level scale), and
        # by at least min_ridge_fraction of what an ideal shaft shows through the fitted PSF and range.
        # (while tracking, continuity is evidence too: tissue beside a followed shaft makes it less of a ridge)
        # The ideal shaft's ridge is taken with its side lines where the measurement put them (``side``, from
        # the PSF measured from the speckle), not where the template's own PSF would: nearer side lines see more
        # of the shaft's blur, for the ideal shaft as for the real one.
        # (not while tracking, which asks only min_ridge_ratio: the ~60 us would be on every update's candidates)
        ideal = math.nan if local else ridge_ratio(m.radius_mm, su, sw, dr, _lobe, side)
        need = max(m.min_ridge_ratio, 0.0 if local else m.min_ridge_fraction * ideal)
        if contrast < need * (value - bg.median) or (m.min_contrast is not None and contrast < m.min_contrast):
            return self._reject(f"ridge {contrast / max(value - bg.median, 1e-9):.2f} < {need:.2f}")
        if not local and _inside_fraction(sampler, (centre - side * u)[None], d[None], length, 0.5)[0] < 0.5:
            # The ridge's far side (the line its side offset behind the leading surface, along the beam) lies
            # mostly beyond the field's far edge: the shaft's own rim and shadow are out of view, and a sheet of
            # tissue the edge cuts is a ridge there too (a heart wall at the bottom of the field, its deeper
            # part outside). Not a detection; a followed shaft may sink that deep.
            return self._reject("at the field's far edge")
        tip_source, roll, found = "extent", None, None
        if m.markers is not None:
            u_tip = toward_probe(fov, surface_tip, d)
            fit_m = self._markers(sampler, surface_tip, d, u_tip, prev, t_s, firm_mm=firm_s - tip_s, local=local,
                                  visible_mm=end_s - tip_s)
            if handle_gap > m.max_handle_gap_mm and (prev is None or prev.direction is None):
                # Both ends of the visible shaft lie inside the field, so neither is known to be the
                # handle's: the tip is the end whose markers fit (the better fit where both seem to).
                far_tip = c + end_s * d
                flip = self._markers(sampler, far_tip, -d, toward_probe(fov, far_tip, -d), prev, t_s,
                                     visible_mm=end_s - tip_s)
                if flip is not None and (fit_m is None or flip.scores.sum() > fit_m.scores.sum()):
                    fit_m, d, surface_tip, u_tip = flip, -d, far_tip, toward_probe(fov, far_tip, -d)
                    c, tip_s, end_s, firm_s = far_tip, 0.0, end_s - tip_s, 0.0
                    u, w = cross_section_frame(fov, surface_tip + 0.5 * length * d, d)
            if fit_m is not None:
                surface_tip = surface_tip + fit_m.tip_offset_mm * d
                tip_source = "markers"
                pts = surface_tip[None] + (fit_m.offsets_mm - fit_m.tip_offset_mm)[:, None] * d[None]
                found = pts - m.radius_mm * toward_probe(fov, pts, d)
                # The helix is seen where it faces the beam: at the beam's azimuth about the shaft, which is
                # the roll reference's (-z) only for parallel beams.
                e1, e2 = geometry.roll_reference(d)
                n_helix = toward_probe(fov, pts[2], d)
                roll = (fit_m.roll_rad + math.atan2(float(n_helix @ e2), float(n_helix @ e1))) % (2 * math.pi)
        if require_markers and tip_source != "markers":
            return self._reject("no markers")
        if not local and tip_gap < _TIP_IN_FIELD_MM:
            # Both ends of the echo run to the field's edge: no tip in view. A detection needs one (a pose
            # is a tip to guide); such a line is a streak through the field (a grating lobe at the edge of
            # the insonified region, a string) or a shaft whose tip is out of view. While tracking, a
            # shaft followed so far may leave the field tip first.
            return self._reject("no tip in the field")
        # Through a wide PSF, or one that could not be measured (no speckle in view), the visible echo blooms
        # past the shaft's ends; through a sharp one the visible extent is the shaft's.
        speckle = None if self._speckle is None else self._speckle[1]
        if speckle is None or self._wide(w):
            # 6 dB in grey levels: on the display's range where its speckle tells it (psf.estimate_dynamic_range_db),
            # else on the gate's best template's (a coarse bank: 35 dB was chosen for the 60 dB xtarget_A_4)
            range_db = dr if self._range_db is None else self._range_db
            bloom, bloom_far = self._half_amplitude_blooms(sampler, c, d, tip_s, end_s, range_db)
        else:
            bloom, bloom_far = 0.0, 0.0
        if tip_source == "extent":
            surface_tip = surface_tip + bloom * d  # the visible echo blooms past the tip
        # the far end blooms too where its echo fades inside the field (an end, not the shaft cut by the
        # field's edge: there the echo is still at the shaft's level, and the bloom comes out ~0)
        deblurred = end_s - tip_s - bloom - bloom_far
        if (tip_source != "markers" or not local) and deblurred < m.min_visible_length_mm:
            # A shaft shorter than a detection accepts (the tracking minimum lets one leaving the field
            # be followed) must show its markers: a line that runs off a short visible shaft into
            # tissue beyond its tip (the X, a leaflet) is as long, but has none.
            return self._reject("short without markers")
        if handle_gap > m.max_handle_gap_mm and tip_source != "markers" and not (
                self._gap_pass == "long" and deblurred >= m.min_gapped_length_mm):
            # Both ends inside the field and no markers: a shaft whose far part faded before the field's
            # edge, or something lying wholly inside the field (a string, a tissue edge). A detection's
            # last pass takes it for a shaft where it runs on longer than such things do.
            return self._reject(f"handle gap {handle_gap:.1f} mm without markers")
        if tip_source == "extent" and prev is not None and prev.tip_source in ("markers", "previous"):
            # Without markers the visible tip is a poor guess (tissue touching the tip hides its end or
            # runs on from it): keep the previous tip on the new axis where it lies beyond the visible
            # shaft (hidden); where the shaft is seen beyond it, the instrument has advanced.
            # (a re-detection keeps it only where the visible tip jumped implausibly far from it)
            prev_s = float(np.dot(prev.tip_mm + m.radius_mm * toward_probe(fov, prev.tip_mm, d) - surface_tip, d))
            if (prev_s < 1.5) if local else (abs(prev_s) > m.max_tip_jump_mm):
                surface_tip = surface_tip + prev_s * d
                tip_source = "previous"
        if fit is not None and not local:
            # The gates above saw the leading-peak line (robust to a metal shaft's reverberation or tissue
            # below the shaft pulling the fit away). A detection's pose is measured on the brightest echo of
            # each cross-section instead, within the fit's +-1.4 mm window about that line (two passes): the
            # primary reflection of the rim facing the beam. The leading peak is biased toward the probe
            # where the PSF's tails bloom above a bright surface, the more so the deeper the shaft lies (a
            # fixed aperture's PSF widens with depth), which tilts a shaft that crosses depths. Measured
            # (2026-12-25): physics set angle RMS 2.80 -> 2.49 deg, centreline offset max 2.34 -> 1.49 mm;
            # `experiment tank` tape steel 0.24 -> 0.20 deg mean error, anchor driver 0.41 -> 0.40 deg RMS.
            # Only the pose moves: which candidates pass is unchanged. Not while tracking: there one pass of it
            # costs 0.42 ms median per update (the update is ~6 ms; the demo's p99 receive-to-pose has little
            # room), though it would lower the servo tank's tracked errors from 0.52 deg / 0.32 mm to 0.41 deg /
            # 0.25 mm (250 volumes, bench track's sequence).
            # Through a wide PSF it spans the refined line's visible shaft, from that line: the first extent,
            # seen along a candidate a few degrees off the shaft, can cover only part of the blurred ribbon (on
            # rod_A_phi20_theta20 the candidates' poses spread over 0.2-4.5 deg with the first extent's span,
            # 0.6-1.0 deg with this; physics set angle RMS 2.55 -> 2.32 deg). Through a sharp one the first
            # extent already follows the shaft, and the fit from the leading-peak line over that span measured
            # better on echoguide's tank (anchor driver 0.40 against 0.46 deg RMS over the refined span).
            c_r, d_r, t_r, e_r = refined
            if self._wide(w):
                bright = fit_ridge_line(sampler, c_r, d_r, t_r + 1.5, min(e_r, t_r + 60.0), half_width_mm=ribbon,
                                        iterations=2)
                span = (t_r, e_r)
            else:  # (the fit's own offsets: a marker flip above may since have re-based c, tip_s and d)
                bright = fit_ridge_line(sampler, fit.center_mm, fit.direction, fit_from, fit_to, half_width_mm=ribbon,
                                        iterations=2)
                span = (fit_from - 1.5, fit_to)
            if bright is not None:
                c_b, d_b = bright.center_mm, bright.direction
                turned = ribbon_refit(c_b, d_b, *span)
                c_b, d_b = (c_b, d_b) if turned is None else turned
                d_b = d_b if float(d_b @ d) > 0 else -d_b
                surface_tip = c_b + float((surface_tip - c_b) @ d_b) * d_b
                d = d_b
        # The axis lies one radius from the leading surface, away from the probe along the beam at each
        # point (the surface seen is the part of the rim facing the beam): move both ends of the visible
        # surface line (up to one segment) and join them.
        far = surface_tip + min(max(end_s - tip_s, 5.0), m.segment_length_mm) * d
        tip = surface_tip - m.radius_mm * toward_probe(fov, surface_tip, d)
        axis = far - m.radius_mm * toward_probe(fov, far, d) - tip
        axis_d = axis / _norm(axis)
        # next frame's segment: on the shaft from the tip, over its visible part (at least 15 mm)
        length = float(np.clip(end_s - tip_s, 15.0, m.segment_length_mm))
        centre = surface_tip + 0.5 * length * d
        us_from_instr = geometry.frame_from_axis(tip, axis_d, roll if roll is not None else 0.0)
        logger.debug("pose: ridge ratio %.2f (ideal %.2f), ncc %.2f, psf %s, visible %.1f mm, bloom %.1f mm, "
                     "handle gap %.1f mm", contrast / max(value - bg.median, 1e-9), ideal, score,
                     m.template_params[best], end_s - tip_s, bloom, handle_gap)
        kw = {"tip_mm": tip, "direction": axis_d, "roll_rad": roll, "us_from_instr": us_from_instr,
              "axis_score": float(contrast), "ncc": float(score), "markers": found, "tip_source": tip_source}
        return _Candidate(contrast * score, Line(centre, d, value), length, kw, _Psf(su, sw, dr), float(deblurred),
                          surface_tip, float(end_s - tip_s), ribbon, self._wide(w), self._speckle_along(d))

    @staticmethod
    def _half_amplitude_blooms(sampler, c, d, tip_s: float, end_s: float, range_db: float) -> tuple[float, float]:
        """How far the visible shaft runs past its ends (mm, at the tip and at the far end) through a wide PSF.

        A blurred step falls to half its amplitude (-6 dB) at the step itself, whatever the blur's shape
        and size: the shaft ends at the outermost points of its visible extent where the line's echo
        (box-filtered over 1.5 mm) is within 6 dB of the shaft's median level along it, ``6 / DR * 255``
        grey levels on a display linear in dB over ``DR`` (``range_db``: measured from the speckle, else the
        gate's best template's). An end cut by the field's edge is still at the shaft's level there, and
        blooms by no more than the box filter's reach: the filter pads the sampled extent with zeros, so
        the last samples at either end fall below the threshold whatever the echo does (0.5-0.75 mm
        measured on the pyramidal tank, 2026-12-25). This needs no PSF model, so it holds where no speckle is in view to measure one, and where a strong
        echo in water (a target string) blooms far past its ends through the PSF's tails.
        """
        step = 0.25
        s = np.arange(tip_s, end_s + 1e-9, step)
        if len(s) < 8:
            return 0.0, 0.0
        line = sampler.sample_offsets(c[None], s[:, None] * d[None])[0]
        k = max(1, int(round(1.5 / step)))
        q = np.convolve(line, np.ones(k) / k, mode="same")
        level = float(np.median(q))
        above = np.flatnonzero(q >= level - 6.0 / max(range_db, 1e-6) * 255.0)
        if above.size == 0:
            return 0.0, 0.0
        return float(above[0] * step), float((len(s) - 1 - above[-1]) * step)

    def _ribbon_direction(self, sampler, c, d, tip_s: float, end_s: float) -> np.ndarray | None:
        """The shaft's direction from a weighted fit through its whole bright ribbon, where the PSF is wide.

        With a lateral PSF much wider than a voxel, the ridge centre of each cross-section wanders with the
        speckle of the shaft's own coating (a diffuse surface is a field of scatterers) and the centres'
        line tilts by degrees. A total-least-squares line through every ribbon voxel, weighted by how far
        it stands above half of the brightest voxel of its 2 mm stretch, averages that speckle over the
        ribbon's whole width and length. The ends are left out by two PSF sigmas (the blur blooms past the
        tip and is cut by the field's edge). None where the measured PSF is sharp (the ridge centres are
        then the better estimate) or the ribbon too short.
        """
        m = self.model
        u, w = cross_section_frame(sampler.field_of_view, c, d)
        if not self._wide(w):
            return None
        speckle = self._speckle[1]
        sig_w = speckle.along(w)
        margin = 2.0 * speckle.along(d)
        s0, s1 = tip_s + margin, min(end_s, tip_s + 60.0) - margin
        if s1 - s0 < 10.0:
            return None
        half = m.radius_mm + 1.5 * sig_w
        vol = sampler.volume
        ends = np.stack([c + s0 * d, c + s1 * d])
        ijk = vol.ijk_from_us_points(np.concatenate([ends - half, ends + half]))
        lo = np.maximum(np.floor(ijk.min(axis=0)).astype(int), 0)
        hi = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + 1, np.array(sampler.voxels.shape[::-1]))
        sub = np.asarray(sampler.voxels[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]], dtype=np.float64)
        if sub.size == 0:
            return None
        kk, jj, ii = np.nonzero(sub > 0)
        vals = sub[kk, jj, ii]
        pts = vol.us_from_ijk_points(np.stack([ii + lo[0], jj + lo[1], kk + lo[2]], axis=1).astype(np.float64))
        pivot = c.copy()
        for _ in range(3):
            rel = pts - pivot
            t = rel @ d
            dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
            sel = (t >= s0) & (t <= s1) & (dist <= half)
            if sel.sum() < 50:
                return None
            v, p, tt = vals[sel], pts[sel], t[sel]
            bins = np.floor((tt - s0) / 2.0).astype(int)
            top = np.zeros(int(bins.max()) + 1)
            np.maximum.at(top, bins, v)
            wgt = np.clip(v - 0.5 * top[bins], 0.0, None)
            if not wgt.sum() > 0:
                return None
            cen = (wgt[:, None] * p).sum(axis=0) / wgt.sum()
            _, _, vt = np.linalg.svd((p - cen) * np.sqrt(wgt)[:, None], full_matrices=False)
            dn = vt[0] if vt[0] @ d > 0 else -vt[0]
            pivot = cen + float((pivot - cen) @ dn) * dn
            d = dn
        return d

    def _cross_section_ncc(self, sampler, center, d, u, w, length_mm: float | None = None,
                           allowed: np.ndarray | None = None) -> tuple[float, int]:
        """Eq. 3.12 between the template and the median projection along the candidate segment.

        The median (not the mean) along the segment keeps clutter that crosses
        only part of it (a wall, a leaflet) out of the cross-section.
        """
        m = self.model
        pa, pb, bank = m._gate  # the probe-facing pixels compared with the template bank
        s = np.arange(-0.5, 0.5 + 1e-9, 1.0 / 30) * (m.segment_length_mm if length_mm is None else length_mm)
        plane = pa[:, None] * u[None] + pb[:, None] * w[None]
        img = _median_over_rows(sampler.sample_offsets(center[None] + s[:, None] * d[None], plane))
        img = img - img.mean()
        den = float(np.sqrt(img @ img))
        if not den > 0:
            return 0.0, 0
        if allowed is None:
            scores = bank @ img
            k = int(np.argmax(scores))
            return float(scores[k]) / den, k
        idx, sub = self._sub_bank(allowed)
        scores = sub @ img
        j = int(np.argmax(scores))
        return float(scores[j]) / den, int(idx[j])

    def _sub_bank(self, allowed: np.ndarray):
        """(indices, rows) of the gate's bank that ``allowed`` keeps; the last one is kept (while tracking the
        allowed set rarely changes, and copying the rows every volume would cost more than the product)."""
        key = allowed.tobytes()
        if self._bank_cache is None or self._bank_cache[0] != key:
            idx = np.flatnonzero(allowed)
            self._bank_cache = (key, idx, np.ascontiguousarray(self.model._gate[2][idx]))
        return self._bank_cache[1], self._bank_cache[2]

    def _candidate_psf(self, sampler, c, d, local: bool) -> _Psf:
        """The PSF on this candidate's cross-section. While tracking: the one the gate's best template
        fitted on the last pose. Otherwise: measured from the volume's speckle where it has some, else the
        gate's best template on this candidate."""
        m = self.model
        if m.gate == "thesis" or len(m.template_params) == 1:
            su, sw, dr, _ = m.template_params[0]
            return _Psf(su, sw, dr)
        if local and self._psf is not None:
            return self._psf
        u, w = cross_section_frame(sampler.field_of_view, c, d)
        speckle = None if self._speckle is None else self._speckle[1]
        if speckle is not None:  # the PSF measured from the volume's speckle, on this cross-section
            return _Psf(speckle.along(u), speckle.along(w), _SHARP_PSF.range_db)
        _, k = self._cross_section_ncc(sampler, c, d, u, w, allowed=self._allowed_templates(u, w))
        su, sw, dr, _ = m.template_params[k]
        return _Psf(su, sw, dr)

    def _speckle_along(self, d) -> float:
        """The PSF's sigma (mm) along ``d`` measured from the volume's speckle (0 where unmeasured)."""
        speckle = None if self._speckle is None else self._speckle[1]
        return 0.0 if speckle is None else speckle.along(d)

    def _wide(self, w) -> bool:
        """Whether the PSF measured from the volume's speckle is wide across the shaft (``wide_psf_mm``)."""
        speckle = None if self._speckle is None else self._speckle[1]
        return bool(speckle is not None and self.model.wide_psf_mm is not None
                    and speckle.along(w) >= self.model.wide_psf_mm)

    def _extent(self, sampler, bg, center, d, prev, keep_orientation: bool = False, side_mm: float | None = None):
        """Visible shaft along the line: (tip offset, far-end offset, direction, firm tip offset, handle gap,
        tip gap): offsets from ``center`` along the returned direction, oriented tip -> handle; the firm
        tip is where the ridge from the centre was first interrupted (the tip end is less sure beyond
        it); the handle gap and the tip gap (mm) are how far the visible echo ends before the field's
        edge at either end (the tip gap inf where the tip end runs on into tissue). None if the line is
        not a ridge there."""
        nz, ny, nx = sampler.voxels.shape
        # The line from the centre to either edge of the box: from a centre near one face the far face can
        # lie up to the whole diagonal away. (Half of it, as sampled until 2026-12-25, cut the line short
        # there, and that end seemed to reach the edge: a wrong handle side, rod_B_phi45 of the physics set
        # reported with its tip at the handle end.) The samples of the half diagonal's grid are kept and
        # the grid is continued by whole steps either side: where the old line was not cut short, nothing
        # changes.
        reach = sampler.half_diagonal_mm
        step = 0.25
        s = np.arange(-reach, reach + step, step)
        more = step * np.arange(1, len(s) // 2 + 1)
        s = np.concatenate([s[0] - more[::-1], s, s[-1] + more])
        k = max(1, int(round(1.5 / step)))
        box = np.ones(k) / k
        c0 = int(np.argmin(np.abs(s)))
        half = int(round(0.5 * self.model.segment_length_mm / step))
        # Only the part of the grid that can be read: the line's interval in the box (solved on the affine
        # map, two samples of margin) and the level window about the centre, with the box filter's margin.
        # Outside it nothing is inside the field and nothing is sampled, so the walk sees the same.
        s_lo, s_hi = _box_interval(sampler.to_ijk(center[None])[0], sampler.vectors_to_ijk(d[None])[0],
                                   (nx - 1, ny - 1, nz - 1))
        b0, b1 = (int(np.searchsorted(s, s_lo)) - 2, int(np.searchsorted(s, s_hi)) + 2) if s_lo <= s_hi else (c0, c0)
        w0 = max(min(b0, c0 - half) - k - 1, 0)
        w1 = min(max(b1, c0 + half) + k + 1, len(s) - 1) + 1
        s, c0 = s[w0:w1], c0 - w0
        pts = center[None] + s[:, None] * d[None]
        ijk = sampler.to_ijk(pts)
        inside = np.all((ijk >= 0) & (ijk <= np.array([nx - 1, ny - 1, nz - 1])), axis=1)
        inside &= sampler.field_of_view.contains(pts)  # a sector's edge is the field's edge
        # Ridge profile: the line's intensity minus the brightest parallel line beside it.
        # Beyond the tip the line runs into blood (dark) or tissue (bright on both sides):
        # either way the ridge ends there.
        e1, e2 = cross_section_basis(d)
        off = self.model.radius_mm + 2.0 if side_mm is None else side_mm
        inside_idx = np.flatnonzero(inside)  # one run: a line meets the box in one interval
        if inside_idx.size == 0 or not inside[c0]:
            return self._reject("centre outside")  # refined past the field's edge: no shaft here
        # Only the samples that are used (the field's part of the line and the level window), with
        # the box filter's margin, are taken; the rest stays 0 and is never read.
        a0 = max(min(int(inside_idx[0]), c0 - half) - k, 0)
        a1 = min(max(int(inside_idx[-1]), c0 + half) + k, len(s) - 1) + 1
        q = np.zeros(len(s))
        side = np.zeros((4, len(s)))
        # the line and its four parallels (off mm to either side along e1 and e2), one call
        lines = sampler.sample_offsets(center[None] + off * np.stack([np.zeros(3), e1, -e1, e2, -e2]),
                                       s[a0:a1, None] * d[None])
        q[a0:a1] = np.convolve(lines[0], box, mode="same")
        for r in range(4):
            side[r, a0:a1] = np.convolve(lines[r + 1], box, mode="same")
        qs = q - side.max(axis=0)
        level = float(np.median(qs[max(c0 - half, 0): c0 + half + 1]))
        if not (level > 0 and q[c0] > bg.median):
            return self._reject(f"no ridge (level {level:.0f})")
        thr = 0.4 * level
        # Bright along the line but not a ridge: the shaft beside bright tissue (it crosses a
        # wall or runs along a leaflet). Such stretches are bridged up to extent_bridge_mm;
        # dark stretches (past the tip, in blood or water) only up to extent_gap_mm.
        q_level = float(np.median(q[max(c0 - half, 0): c0 + half + 1]))
        q_thr = bg.median + 0.6 * (q_level - bg.median)
        gap = int(round(self.model.extent_gap_mm / step))
        bridge = int(round(self.model.extent_bridge_mm / step))
        resume = max(1, round(self.model.extent_resume_mm / step))
        ridge = (qs >= thr) & inside
        walk = _sk.extent_walk if self.backend == "numba" else _extent_walk_python
        (lo, lo_through, lo_firm), (hi, hi_through, hi_firm) = (
            walk(ridge, q, inside, q_thr, c0, sign, gap, bridge, resume) for sign in (-1, 1))
        # Distances (mm, along the line) from each end of the visible shaft to the volume boundary.
        to_edge_lo = (lo - inside_idx[0]) * step
        to_edge_hi = (inside_idx[-1] - hi) * step
        if keep_orientation or (prev is not None and prev.direction is not None):
            handle_plus = True  # d is already oriented (refit, or aligned with the previous frame)
        else:
            # The shaft enters from outside the field: its handle end is the one nearer the
            # boundary; its tip ends inside.
            handle_plus = to_edge_hi <= to_edge_lo
        # A shaft that runs into bright tissue reaching the field's edge (a wall it crosses) and is
        # not seen again does reach the edge.
        handle_gap_mm = (0.0 if hi_through else to_edge_hi) if handle_plus else (0.0 if lo_through else to_edge_lo)
        if handle_gap_mm > self.model.max_handle_gap_mm and self._gap_pass == "edge":
            # both ends inside the field: not a shaft entering it (e.g. a target string); in _best_pose's
            # later passes a pose must then show its markers, or (detecting) be long (_evaluate): a shaft's
            # far part can fade below the display's floor before the field's edge (its echo falls with the
            # incidence angle, or the receive aperture no longer reaches there)
            return self._reject(f"handle gap {handle_gap_mm:.1f} mm")
        # (the tip end beyond a bridged stretch is less sure: markers may lie up to the firm end)
        # how far the tip end's echo stops short of the field's edge (inf where it runs on into tissue)
        tip_gap_mm = ((math.inf if lo_through else to_edge_lo) if handle_plus
                      else (math.inf if hi_through else to_edge_hi))
        if handle_plus:
            return float(s[lo]), float(s[hi]), d, float(s[lo_firm]), handle_gap_mm, tip_gap_mm
        return -float(s[hi]), -float(s[lo]), -d, -float(s[hi_firm]), handle_gap_mm, tip_gap_mm

    def _markers(self, sampler, surface_tip, d, u, prev, t_s: float, firm_mm: float = 0.0,
                 local: bool = False, visible_mm: float = 0.0) -> mk.MarkerFit | None:
        """Marker triple on the axis slice; ``firm_mm``: how far beyond the visible tip the ridge is
        sure (the visible tip may lie in tissue touching the shaft's tip, up to that far beyond it);
        ``local``: see :meth:`_evaluate` (without it, only the previous tip is a prior); ``visible_mm``:
        the visible shaft's length from ``surface_tip`` (the profile fallback's brightness reference)."""
        layout = self.model.markers
        px = 0.2
        back = self.model.marker_search_back_mm
        s = np.arange(-4.0 - back, layout.helix_start_mm + layout.helix_pitch_mm + 4.0, px)
        # The bands are seen through the PSF: sharp along the shaft on echoguide's own simulator's volumes,
        # several mm on a small-aperture matrix array. Blur the template by the measured PSF where it is
        # wider than the bands themselves.
        speckle = None if self._speckle is None else self._speckle[1]
        blur_s = speckle.along(d) if speckle is not None else 0.0
        blur_s = blur_s if blur_s > layout.band_width_mm else 0.0
        blur_h = max(0.35, speckle.along(u)) if blur_s > 0 else 0.35
        margin = 1.0 + (2 * blur_h if blur_s > 0 else 0.0)
        h = np.arange(-margin, layout.height_mm + margin + 1e-9, 0.25)
        img = sampler.sample_offsets(surface_tip[None] + h[:, None] * u[None], s[:, None] * d[None])  # (h, s)
        tmpl = mk.marker_template(layout, px, h, blur_along_mm=blur_s, blur_height_mm=blur_h)
        score = mk.match_profile(img, tmpl)
        offset0 = s[0] + 0.5 * (tmpl.shape[1] - 1) * px  # s of the template centre at column 0
        prev_tip, prev_tol, prev_roll = None, 0.0, None
        if prev is not None and prev.tip_mm is not None and prev.tip_source == "markers":
            prev_surface = prev.tip_mm + self.model.radius_mm * u
            prev_tip = float(np.dot(prev_surface - surface_tip, d))
            if local:
                prev_tol = self.model.max_tip_jump_mm + self.model.max_tip_speed_mm_s * abs(t_s - prev.timestamp_s)
                prev_roll = prev.roll_rad
            else:  # a re-detection: as far as the previous tip may be, and no other priors
                prev_tol = 4.0
        # the visible echo starts up to ~2 PSF sigmas before the true tip (the blur blooms past it)
        kw = {"extent_tip_mm": 0.0, "prev_tip_mm": prev_tip, "prev_tol_mm": prev_tol, "extent_before_mm": back + 3.0,
              "extent_tol_mm": 3.0 + 2.0 * blur_s + (float(np.clip(firm_mm, 0.0, 8.0)) if prev_roll is not None else 0.0),
              "roll_from": self.model.roll_from}
        fit = self._assign(score, px, offset0, self.model.marker_ncc_threshold,
                           {**kw, "layout": layout, "prev_roll_rad": prev_roll})
        if fit is None and prev_roll is not None and self.model.track_marker_ncc_threshold < self.model.marker_ncc_threshold:
            # Tissue touching the shaft dims the markers: while tracking, a full triple that agrees
            # with the previous tip and roll may be fainter (no pairs at this level).
            fit = self._assign(score, px, offset0, self.model.track_marker_ncc_threshold,
                               {**kw, "layout": layout, "prev_roll_rad": prev_roll, "pairs": False})
        # The template's band shape holds where the PSF along the shaft is no wider than the bands; through
        # a wider one, or one that could not be measured (no speckle in view), fall back on the profile.
        if fit is None and self.model.marker_profile_prominence is not None and (speckle is None or blur_s > 0):
            fit = self._profile_markers(sampler, surface_tip, d, u, visible_mm,
                                        {**kw, "layout": layout, "prev_roll_rad": prev_roll, "pairs": False})
        return fit

    def _profile_markers(self, sampler, surface_tip, d, u, visible_mm: float, kw) -> mk.MarkerFit | None:
        """Markers as the peaks of the leading surface's brightness along the shaft (a fallback).

        The NCC template (thesis Eq. 3.12) assumes the bands' shape survives the PSF; through a PSF
        wider than the bands, or without speckle to measure it, the template misses them. Every band
        is still a local maximum of the surface's echo along the shaft (it is raised and brighter), so
        the profile's peaks, each scored by its prominence over the profile's range, go through the
        same layout check (:func:`~echoguide.track.markers.assign_markers`: ring spacing, helix range,
        extent, previous frame) as the template's. The bands are the shaft's brightest echoes (raised,
        and of a brighter material): the profile's range is that of the whole visible shaft, so that the
        fainter far part of a shaft, or tissue beyond its tip, does not make its own peaks markers.
        """
        from scipy.signal import find_peaks

        layout = self.model.markers
        px = 0.25
        back = self.model.marker_search_back_mm
        end = layout.helix_start_mm + layout.helix_pitch_mm + 4.0
        s = np.arange(-4.0 - back, max(end, float(visible_mm)) + 1e-9, px)
        # heights about the leading surface: the band's rise and a millimetre either side (the surface
        # found by the axis fit is within that of the true one)
        h = np.arange(-1.5, layout.height_mm + 1.5 + 1e-9, 0.25)
        img = sampler.sample_offsets(surface_tip[None] + h[:, None] * u[None], s[:, None] * d[None])  # (h, s)
        prof = np.convolve(img.max(axis=0), np.ones(3) / 3.0, mode="same")
        shaft = (s >= 0.0) & (s <= max(float(visible_mm), end))
        floor = float(np.median(prof[shaft]))
        span = float(prof[shaft].max() - floor)
        if not span > 0:
            return None
        sep = max(1, int(round(0.5 * (layout.ring_offsets_mm[1] - layout.ring_offsets_mm[0]) / px)))
        pk, props = find_peaks(prof, prominence=self.model.marker_profile_prominence * span, distance=sep)
        pk, prom = pk[s[pk] <= end], props["prominences"][s[pk] <= end]
        if len(pk) < 3:
            return None
        # a band is among the shaft's brightest echoes: its height over the shaft's median, and its prominence
        score = np.minimum(prom, prof[pk] - floor) / span
        return mk.assign_markers(s[pk], score, **kw)

    @staticmethod
    def _assign(score, px, offset0, min_score, kw) -> mk.MarkerFit | None:
        peaks = mk.find_peaks(score, px, min_score=min_score, min_separation_mm=2.0)
        if len(peaks) < 2:
            return None
        pk = np.asarray(peaks)
        inner = np.clip(pk, 1, len(score) - 2)
        fm, f0, fp = score[inner - 1], score[inner], score[inner + 1]
        den = fm - 2 * f0 + fp
        frac = np.where(den < 0, np.clip(0.5 * (fm - fp) / np.where(den < 0, den, -1.0), -0.5, 0.5), 0.0)
        peak_mm = offset0 + (pk + frac) * px  # sub-pixel (parabolic) marker positions
        return mk.assign_markers(peak_mm, score[peaks], **kw)


def _longest_on_the_line(best: _Candidate, accepted: list[_Candidate]) -> _Candidate:
    """The accepted candidate that saw the most of the best one's shaft.

    The visible extent is the instrument's, not the search's: a walk along the shaft that starts on its
    far part can be stopped by a dark gap (between marker bands, a stretch at grazing incidence) that a
    walk started nearer the tip bridges, and a shorter stretch is often the brighter ridge but fixes the
    axis less well (a line fitted over a length L is good to ~L^-1.5 in angle). A longer candidate whose
    visible shaft holds the best one's (its segment's ends and middle within the longer one's ribbon: the
    radius and the measured PSF's lateral blur, :meth:`_Psf.ribbon_half_width_mm`, and along its visible
    extent) is the same shaft seen better. Of those whose deblurred visible extent is within one PSF sigma
    along the shaft of the longest (extents closer than that are the same to the measurement), the best
    score gives the pose; never one without markers in place of one whose markers were identified (they
    are the instrument's own signature, and fix its tip). Only through a wide PSF
    (``InstrumentModel.wide_psf_mm``): through a sharp one every candidate's fit settles on the same axis
    to a fraction of a degree, and the best score stands, unless it has no markers and a candidate on its
    line has them identified (then the best of those: a visible tip can end short of the true one).
    """
    ends = np.array([[-0.5], [0.0], [0.5]]) * best.length_mm
    pts = best.line.center_mm[None] + ends * best.line.direction[None]

    def on_line(ev: _Candidate, v: np.ndarray) -> tuple[bool, np.ndarray]:
        d = ev.line.direction
        along = v @ d
        off = v - along[:, None] * d[None]
        return bool(np.all(np.sqrt((off * off).sum(axis=1)) <= ev.ribbon_mm)), along

    def holds(ev: _Candidate) -> bool:
        near, along = on_line(ev, pts - ev.surface_tip_mm[None])
        return near and bool(np.all((along >= -ev.ribbon_mm) & (along <= ev.visible_mm + ev.ribbon_mm)))

    marked = best.pose_kw["tip_source"] == "markers"
    if not best.wide:
        if marked:
            return best
        # The same shaft (its segment within the other's ribbon) with its markers identified: they are the
        # instrument's own signature and fix its tip, where the visible tip can end short of the true one
        # (tissue touching it). Their tip moves the surface tip, so only the line is compared.
        signed = [ev for ev in accepted if ev.pose_kw["tip_source"] == "markers"
                  and on_line(ev, pts - ev.line.center_mm[None])[0]]
        return max(signed, key=lambda ev: ev.score) if signed else best
    same = [ev for ev in accepted
            if ev is best or (ev.deblurred_mm > best.deblurred_mm and holds(ev)
                              and (ev.pose_kw["tip_source"] == "markers" or not marked))]
    longest = max(ev.deblurred_mm for ev in same)
    return max((ev for ev in same if ev.deblurred_mm >= longest - best.sigma_along_mm), key=lambda ev: ev.score)


def _median_over_rows(a: np.ndarray) -> np.ndarray:
    """``np.median(a, axis=0)`` of an (n, m) array, the same values in a fifth of the time: partitioning
    the contiguous transpose's rows (np.median partitions along the strided axis; ~400 against ~70 us for
    the gate's 31 x 684 cross-section stack, once per tracked volume)."""
    n = a.shape[0]
    t = np.ascontiguousarray(np.asarray(a, dtype=np.float64).T)
    k = n // 2
    if n % 2:
        t.partition(k, axis=1)
        return t[:, k].copy()
    t.partition([k - 1, k], axis=1)
    return 0.5 * (t[:, k - 1] + t[:, k])


def _box_interval(ijk0: np.ndarray, dijk: np.ndarray, hi) -> tuple[float, float]:
    """The interval of s (mm) where ``ijk0 + s * dijk`` lies in the box ``[0, hi]`` per axis (lo > hi: none)."""
    s_lo, s_hi = -math.inf, math.inf
    for a in range(3):
        if abs(dijk[a]) < 1e-12:
            if not 0.0 <= ijk0[a] <= hi[a]:
                return math.inf, -math.inf
            continue
        t0, t1 = -ijk0[a] / dijk[a], (hi[a] - ijk0[a]) / dijk[a]
        s_lo, s_hi = max(s_lo, min(t0, t1)), min(s_hi, max(t0, t1))
    return s_lo, s_hi


def _extent_walk_python(ridge, q, inside, q_thr: float, c0: int, sign: int, gap: int, bridge: int, resume: int):
    """Follow the shaft's ridge from sample ``c0`` of the line in direction ``sign`` (reference for
    ``_sk.extent_walk``; see :meth:`InstrumentTracker._extent`).

    Parameters
    ----------
    ridge, inside : (n,) bool arrays
        Samples on the ridge, and inside the field.
    q : (n,) array
        The line's (box-filtered) intensity; a non-ridge sample with ``q >= q_thr`` is bright
        tissue beside the shaft (bridged up to ``bridge`` samples), else dark (``gap`` samples).
    resume : int
        After a bridged stretch the ridge must go on for this many samples, and at least as
        long as it was interrupted.

    Returns
    -------
    (last ridge index, whether the walk left the field inside bright tissue, last ridge index
    before the first bridged stretch)
    """
    n = len(ridge)

    def resumes(i, bridged):
        # After a bridged stretch the ridge must go on for as long as it was interrupted, and at
        # least extent_resume_mm (mostly ridge, or up to the field's edge): a structure crossing
        # the line beyond the tip is a ridge for only a millimetre or two.
        j = i + sign * max(resume, bridged)
        lo, hi = (i, min(j, n)) if sign > 0 else (max(j + 1, 0), i + 1)
        n_in = int(inside[lo:hi].sum())
        return n_in < 4 or ridge[lo:hi].sum() >= 0.6 * n_in

    i, last_bright, dark, masked, firm = c0, c0, 0, 0, -1
    while 0 <= i < n and inside[i]:
        if ridge[i] and (dark == 0 and masked == 0 or resumes(i, abs(i - last_bright) - 1)):
            last_bright, dark, masked = i, 0, 0
        elif q[i] >= q_thr:
            firm = last_bright if firm < 0 else firm
            masked += 1
            if masked > bridge:
                return last_bright, False, firm
        else:
            firm = last_bright if firm < 0 else firm
            dark += 1
            if dark > gap:
                return last_bright, False, firm
        i += sign
    return last_bright, masked > 0, (last_bright if firm < 0 else firm)
