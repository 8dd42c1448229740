"""X-fiducial target tracking (thesis section 4.1.2): two crossed strings found with the Radon machinery.

Detection finds thin-line candidates (short Radon segments ranked by ridge
contrast, refined to sub-voxel / sub-degree), completes each candidate with
its best perpendicular partner (one string among the candidates is enough:
in a beating heart most of the strongest ridges are tissue edges), and
keeps the best pair of lines that intersect (closest approach under
``max_gap_mm``) and are perpendicular (within ``perpendicular_tol_deg``),
near both segments' centres. Neither line may be the instrument (along the
excluded :class:`InstrumentPose`'s shaft, or shaft-like: a long ridge that
enters the field from its boundary) nor a short blob (a marker band across
a shaft the instrument tracker has lost), and the pair must score as an X
(:meth:`TargetTracker._lattice_search`: crossing tissue edges lie on a
surface, strings in blood do not). The target is the midpoint of the two
lines' closest approach; its normal is d1 x d2. Detection searches the
whole volume, or only a region of interest: a point given by the caller
(``roi_center_mm``: a surgeon points at the fiducial once) or, for
``memory_s`` after a loss, the last pose.

Tracking moves the whole X by the translation that maximises its X score
(searched on a lattice in the X's own frame, +-``search_radius_mm`` around
the position predicted from the last two poses): the weakest of the four
string arms' mean minus the brightest of the side lines beside them (in the
X's plane and off it), on the 2x pooled volume, so bright tissue around the
fiducial does not pull it away. Then it refines each string locally. The
pair must still pass the tests, with thresholds that also follow the X's
own recent scores, else the volume is reported lost and the tracker
searches again around the last pose, then re-detects.

The side lines, windows and grey-level thresholds above are those of a
sharp PSF: a string's echo about 2 mm wide at half height. A thin string
is a line scatterer, so its echo is the imaging system's PSF cross-section,
log-compressed: an unfocused or low-frequency matrix probe images it 6-14
mm wide, and then the fixed side lines lie inside the strings' own echo.
With ``TargetModel(calibration="measured")`` (the default) detection runs
as above and, where the strings' echo measured on the X (:class:`StringEcho`,
limited by the PSF measured from the volume's speckle where there is some)
reaches past the X score's fixed in-plane side lines, runs again with every
PSF-dependent distance taken from that echo: the blurred X is levelled into
the plane of its echo, turned in it to where its four arms stand out of the
bisectors, and located by a perpendicular two-line fit over its whole echo
(:meth:`TargetTracker._fit_pair`); tracking then fits the moved X the same
way. Where the echo is sharp both calibrations give the same poses.
``calibration="thesis"`` keeps the fixed geometry whatever the PSF.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
from dataclasses import dataclass

import numpy as np

from echoguide.track import _radon_kernels as _k
from echoguide.track import _search_kernels as _sk
from echoguide.track.instrument import InstrumentPose
from echoguide.track.intensity import tracking_voxels
from echoguide.track.psf import estimate_psf
from echoguide.track.radon import _SERIAL_BELOW, BACKENDS, RadonSampler, check_tracking_volume, sample_numpy
from echoguide.track.search import (Line, _cross, _norm, _parabolic_offset, coarse_candidates, fit_ridge_line,
                                    perturbation_bases, perturbation_basis, refine_line, ridge_contrast)
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["TargetModel", "TargetPose", "TargetTracker", "StringEcho", "CALIBRATIONS"]

#: how the tracker's side-line offsets, fit windows and extent limits are set (``TargetModel.calibration``)
CALIBRATIONS = ("measured", "thesis")


@dataclass(frozen=True)
class TargetModel:
    """What the tracker knows about the X fiducial.

    Parameters
    ----------
    string_length_mm : visible length of each string.
    segment_length_mm : Radon segment length (shorter than the strings).
    max_gap_mm : largest closest-approach distance between the two lines.
    perpendicular_tol_deg : allowed deviation of the crossing angle from 90 degrees.
    min_contrast : minimum ridge contrast (grey levels) of each detected string and pose.
    contrast_offset_mm, contrast_offset_across_mm : offsets (mm) of the side segments of the
        ridge contrast: toward / away from the probe, and across (see ``TargetTracker._ridge``).
    instrument_clearance_mm : a candidate within this distance of the excluded
        instrument axis (and within ``instrument_angle_deg`` of it) is the instrument.
    max_string_extent_mm : a ridge longer than this, or reaching the field's
        boundary, is shaft-like and never taken for a string.
    tip_margin_mm : a candidate centred within ``instrument_clearance_mm`` of the excluded
        shaft's axis more than this far behind its tip lies on the instrument's body (its
        markers and rim make short ridges in any direction) and is rejected; the tip itself
        may touch the target.
    shadow_half_width_mm : string cross-sections whose beam passes within this of the
        excluded shaft's axis (its acoustic shadow and the shadow's blurred edge) are left
        out of the string fit.
    memory_s, max_reacquire_mm : for ``memory_s`` (s) after a loss, the tracker first searches
        around the last pose as when tracking, then detects only within ``max_reacquire_mm``
        (mm) of it.
    search_radius_mm, search_step_mm : translation window of ``update`` around the predicted
        position (mm): a lattice of +-``search_radius_mm`` in steps of ``search_step_mm`` in
        the X's plane, and of half that step along its normal. The tank's cam moves the target
        up to ~5 mm between volumes; the mitral annulus at 120 bpm, sampled at 25 volumes/s
        (too slowly for its harmonics to be predicted), up to ~9 mm from one volume to the next.
    prediction_gain : fraction (0..1) of the last inter-volume velocity extrapolated to predict
        the position (1: constant velocity; 0: the last position). 0.5 keeps the largest
        prediction error small both for the smooth cam and for the aliased annulus motion.
    side_offset_mm, normal_offset_mm : distances (mm) of the parallel lines beside each string
        in the tracking score, in the X's plane and along its normal (on the 2x pooled volume,
        whose ridges are wider than the PSF; the strings are thinnest along the beam).
    detect_candidates : number of line candidates (ranked by ridge contrast) that detection
        refines and completes with a perpendicular partner.
    partner_step_deg : angular step (degrees) of the perpendicular-partner search around a
        candidate's axis during detection.
    roi_radius_mm : default radius (mm) of the region searched around ``roi_center_mm`` when a
        caller gives a centre only.
    min_x_score : a detected X's score (grey levels: its weakest string arm's mean minus the
        brightest side line, on the pooled volume; see ``TargetTracker._lattice_search``) must
        reach this. Strings in blood or water score 25-80; crossing tissue edges, which lie on
        a surface, score below 10.
    track_min_contrast, track_min_x_score : the same tests while tracking (grey levels), lower:
        the tracked X is only searched near where it was, and its score on a lattice that is
        not centred on it can be ~30 % lower.
    track_relative : while tracking, the X score and the pose score must also reach this
        fraction of their medians over the last 25 found poses (an X's echo changes slowly;
        when it leaves, or something hides it, the best match nearby scores far lower).
    min_string_extent_mm : a detected string's ridge (see ``max_string_extent_mm``) must be at
        least this long (mm); tracking does not ask for it. Default: 3/4 of ``string_length_mm``
        (a string's echo is its length widened by the PSF, so a whole string shows at least its
        length: detection asks for most of each string, and waits for an X that something hides
        more of; a short streak of tissue crossing another is not a string).
    calibration : {"measured", "thesis"}
        ``"measured"`` (default): the strings' echo widths are measured on the X
        (:class:`StringEcho`: a string is a line scatterer, so its echo *is* the imaging
        system's PSF cross-section, log-compressed); where the echo reaches past the X score's
        fixed in-plane side lines (:meth:`StringEcho.wide`), every distance that depends on the
        PSF follows it (the side lines of the ridge tests and of the X score, the instrument's
        clearance, the windows of the crossing fit, the longest echo a string may have; never
        less than the fixed values above, those of a sharp PSF), the grey-level thresholds are
        taken as fractions of the strings' echo height, and the crossing is located by a
        two-line fit over the whole X (:meth:`TargetTracker._fit_pair`). Where it does not, the
        fixed values above, with the same poses as ``"thesis"``: the fixed values and per-slice
        ridge centres whatever the imaging system (the tracker as tuned on a sharp PSF), kept
        so that the difference can be shown.
    string_echo_mm : (across, axial) half widths at half height (mm) of a string's echo, for a
        user who knows the scanner: used instead of the measured ones (``"measured"`` only).
    """

    string_length_mm: float = 14.0
    segment_length_mm: float = 10.0
    max_gap_mm: float = 1.5
    perpendicular_tol_deg: float = 15.0
    min_contrast: float = 20.0
    instrument_clearance_mm: float = 3.0
    instrument_angle_deg: float = 15.0
    max_string_extent_mm: float = 30.0
    search_radius_mm: float = 10.5
    search_step_mm: float = 1.5
    tip_margin_mm: float = 1.5
    shadow_half_width_mm: float = 1.5
    memory_s: float = 1.0
    max_reacquire_mm: float = 12.0
    prediction_gain: float = 0.5
    side_offset_mm: float = 4.5
    normal_offset_mm: float = 2.25
    detect_candidates: int = 20
    partner_step_deg: float = 10.0
    roi_radius_mm: float = 15.0
    min_string_extent_mm: float | None = None  # None: 0.75 * string_length_mm (see above)
    min_x_score: float = 20.0
    track_min_contrast: float = 12.0
    track_min_x_score: float = 10.0
    track_relative: float = 0.4
    contrast_offset_mm: float = 2.0
    contrast_offset_across_mm: float = 3.0
    calibration: str = "measured"
    string_echo_mm: tuple | None = None

    def __post_init__(self) -> None:
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {self.calibration!r}")
        if self.string_echo_mm is not None:
            echo = tuple(float(v) for v in self.string_echo_mm)
            if len(echo) != 2 or not all(math.isfinite(v) and v > 0 for v in echo):
                raise ValueError("string_echo_mm must be (across, axial) half widths in mm, "
                                 f"got {self.string_echo_mm!r}")
            object.__setattr__(self, "string_echo_mm", echo)
        for name in ("string_length_mm", "segment_length_mm", "max_gap_mm", "search_radius_mm", "search_step_mm",
                     "side_offset_mm", "normal_offset_mm", "partner_step_deg", "roi_radius_mm", "max_reacquire_mm",
                     "contrast_offset_mm", "contrast_offset_across_mm"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if self.min_string_extent_mm is None:
            object.__setattr__(self, "min_string_extent_mm", 0.75 * float(self.string_length_mm))
        v = float(self.min_string_extent_mm)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"min_string_extent_mm must be >= 0, got {self.min_string_extent_mm}")
        if not 0.0 <= self.track_relative < 1.0:
            raise ValueError(f"track_relative must be in [0, 1), got {self.track_relative}")
        if not 0.0 <= self.prediction_gain <= 1.0:
            raise ValueError(f"prediction_gain must be in [0, 1], got {self.prediction_gain}")
        if int(self.detect_candidates) < 1:
            raise ValueError(f"detect_candidates must be >= 1, got {self.detect_candidates}")
        if not 0 < self.perpendicular_tol_deg < 45:
            raise ValueError(f"perpendicular_tol_deg must be in (0, 45), got {self.perpendicular_tol_deg}")
        if self.segment_length_mm > self.string_length_mm:
            raise ValueError("segment_length_mm must not exceed string_length_mm")


@dataclass(frozen=True)
class StringEcho:
    """How wide the X's strings image: half widths (mm) at half height of a string's echo.

    A thin string is a line scatterer: its image is the PSF integrated along the string, i.e.
    the PSF's cross-section, sharp along the beam (the pulse length) and as wide as the lateral /
    elevation beam across it, then widened by log compression (a Gaussian echo of amplitude
    sigma ``s`` falls by ``(255 / DR) 4.34 (r / s)^2`` grey levels at ``r``: a parabola, which
    meets the background at ``sqrt(2)`` times its half width at half height). Measured on the
    grey-level display, half way between the echo's peak and the background beside it, on
    cross-sections of both strings away from the crossing (mean profiles; see
    :meth:`TargetTracker._measure_echo`).

    Attributes
    ----------
    across_mm : across each string, in the X's plane (the wider of the two strings).
    axial_mm : along the X's normal, i.e. roughly along the beam.
    height : grey levels of the weaker string's echo above the background beside it.
    """

    across_mm: float
    axial_mm: float
    height: float = 255.0

    def wide(self, model: "TargetModel") -> bool:
        """Whether the echo reaches (``sqrt(2)`` half widths) past the fixed in-plane side lines of the X
        score (``model.side_offset_mm``): the fixed geometry's side lines then lie in the strings' own
        echo, and the measured geometry, the in-plane turn and the two-line fit take over."""
        return math.sqrt(2.0) * self.across_mm > model.side_offset_mm


@dataclass(frozen=True)
class _Geometry:
    """The tracker's PSF-dependent distances (mm), from a measured :class:`StringEcho` or fixed.

    ``contrast_axial`` / ``contrast_across``: side lines of the ridge tests (along the beam /
    across in the X's plane); ``side`` / ``normal``: side lines of the X score (in the X's plane,
    past the other string / off it); ``fit_radius``: how far from each string the crossing fit
    takes samples; ``max_extent``: the longest echo a string may have; ``arms``: whether the
    ridge tests of a pair are taken on its four arms (away from the crossing) instead of on
    segments centred on it (a side line across a string, in the X's plane, crosses the other
    string); ``clearance`` / ``shadow``: how far from the excluded instrument's axis a line is
    the instrument, and how far its acoustic shadow reaches (the instrument's echo and its
    shadow's edge widen with the PSF as a string's do); ``scale``: the factor on the grey-level
    thresholds (1 for the fixed geometry, whose thresholds are grey levels on a display where the
    strings' echo is at the top; a wide X's are the same fractions of its own echo's height).
    """

    contrast_axial: float
    contrast_across: float
    side: float
    normal: float
    fit_radius: float
    max_extent: float
    arms: bool
    clearance: float
    shadow: float
    scale: float = 1.0

    @classmethod
    def fixed(cls, m: "TargetModel") -> "_Geometry":
        return cls(m.contrast_offset_mm, m.contrast_offset_across_mm, m.side_offset_mm, m.normal_offset_mm,
                   _FIT_RADIUS_MIN_MM, m.max_string_extent_mm, False, m.instrument_clearance_mm,
                   m.shadow_half_width_mm)

    @classmethod
    def of(cls, m: "TargetModel", echo: "StringEcho | None", pooled_voxel_mm: float) -> "_Geometry":
        """Distances for strings whose echo is ``echo`` (None or ``calibration="thesis"``: the fixed ones).

        Side lines must lie where the string's echo has met the background: ``sqrt(2)`` half widths
        at half height out for a log-compressed Gaussian PSF; on the 2x pooled volume (the X score)
        one pooled voxel further. The in-plane side lines of the X score sample the quadrants between
        the arms: past the echo, but within the X's own reach (half a string length minus 1 mm). The
        crossing fit takes the whole echo of each string, the longest echo of a string is its length
        plus its echo's reach at both ends. None of these is less than the fixed value of a sharp PSF.
        """
        if echo is None or m.calibration == "thesis" or not echo.wide(m):
            return cls.fixed(m)
        reach_across = math.sqrt(2.0) * echo.across_mm
        reach_axial = math.sqrt(2.0) * echo.axial_mm
        across = max(m.contrast_offset_across_mm, reach_across)
        wider = across - m.contrast_offset_across_mm  # how much further the echo reaches than a sharp PSF's
        return cls(contrast_axial=max(m.contrast_offset_mm, reach_axial),
                   contrast_across=across,
                   side=min(max(m.side_offset_mm, echo.across_mm),
                            max(m.side_offset_mm, 0.5 * m.string_length_mm - 1.0)),
                   normal=max(m.normal_offset_mm, reach_axial + pooled_voxel_mm),
                   fit_radius=max(_FIT_RADIUS_MIN_MM, reach_across),
                   max_extent=max(m.max_string_extent_mm, m.string_length_mm + 2.0 * reach_across + 2.0),
                   arms=True, clearance=m.instrument_clearance_mm + wider, shadow=m.shadow_half_width_mm + wider,
                   # differences of grey levels are differences of dB in units of DR / 255: as fractions of
                   # the echo's height they hold for any dynamic range, and for an X fainter than the
                   # display's brightest echo
                   scale=min(1.0, max(echo.height, 0.0) / 255.0))


#: smallest reach (mm) of the crossing fit around each string: a sharp PSF's echo down to the background
_FIT_RADIUS_MIN_MM = 2.5

#: widest display dynamic range (dB) a B-mode scanner shows
_MAX_DYNAMIC_RANGE_DB = 60.0
#: A string's echo can be no wider than the PSF allows: half its width at half height is at most this
#: many speckle-measured PSF sigmas. A Gaussian amplitude PSF of sigma s falls by 8.69 (r / s)^2 dB at r
#: (two-way), so the echo of a string at the top of a display of DR dB is half way down (DR / 2) at
#: ``s sqrt(DR / 8.69)``, 2.63 s at 60 dB; the speckle estimate reads ~25 % low on log-compressed
#: displays (:mod:`echoguide.track.psf`).
_HW50_PER_SPECKLE_SIGMA = math.sqrt(_MAX_DYNAMIC_RANGE_DB / (20.0 / math.log(10.0))) / 0.75


@dataclass(frozen=True)
class TargetPose:
    """Tracked X target in the us frame (geometry fields None when ``status == "lost"``).

    ``us_from_target`` is right-handed: x = ``direction1``, z = ``normal`` =
    d1 x d2 (oriented toward the probe), origin ``position_mm``. ``score`` is
    the weaker string's ridge contrast (grey levels).
    """

    status: str
    timestamp_s: float
    position_mm: np.ndarray | None = None
    normal: np.ndarray | None = None
    direction1: np.ndarray | None = None
    direction2: np.ndarray | None = None
    us_from_target: np.ndarray | None = None
    score: float = 0.0
    gap_mm: float = math.nan

    @property
    def found(self) -> bool:
        return self.status != "lost"


def _sample_ijk(sampler: RadonSampler, ijk: np.ndarray) -> np.ndarray:
    """Trilinear samples at (N, 3) index-space points of ``sampler``'s voxels (as ``sampler.sample``)."""
    if sampler.backend == "numba":
        kernel = _k.sample_points_serial if len(ijk) < _SERIAL_BELOW else _k.sample_points
        return kernel(sampler.voxels, ijk)
    return sample_numpy(sampler.voxels, ijk)


def _closest_points(c1, d1, c2, d2):
    """Parameters (t1, t2) of the closest points of two lines c + t d, and their distance."""
    w = c1 - c2
    b = float(np.dot(d1, d2))
    den = 1.0 - b * b
    if den < 1e-9:
        return 0.0, float(np.dot(w, d2)), _norm(w - np.dot(w, d2) * d2)
    dd, e = float(np.dot(d1, w)), float(np.dot(d2, w))
    t1 = (b * e - dd) / den
    t2 = (e - b * dd) / den
    gap = _norm((c1 + t1 * d1) - (c2 + t2 * d2))
    return t1, t2, gap


class TargetTracker:
    """Track the X fiducial from volume to volume.

    Parameters
    ----------
    model : TargetModel
    backend : {"numba", "numpy"}
    """

    _score_memory = 25  # found poses whose scores set the relative tracking thresholds
    _partner_lines = 20  # detection looks for a partner of this many of the strongest candidates
    _max_polished_pairs = 6  # detection polishes and checks at most this many pairs ...
    _enough_pairs = 2  # ... and stops when this many have passed
    _levels = ((1.0, 4.0, 1, True), (0.4, 1.5, 1, False), (0.2, 0.75, 1, False), (0.1, 0.35, 1, False))
    _track_levels = ((0.3, 2.0, 1, False), (0.15, 1.0, 1, False), (0.08, 0.5, 1, False))

    def __init__(self, model: TargetModel | None = None, *, backend: str = "numba") -> None:
        model = TargetModel() if model is None else model
        if not isinstance(model, TargetModel):
            raise TypeError(f"model must be a TargetModel, got {type(model).__name__}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.model = model
        self.backend = backend
        self.reinit_count = 0
        self._lines: tuple[Line, Line] | None = None
        self._history: list[tuple[float, np.ndarray]] = []  # (t, position) of the last two poses
        self._ever_found = False
        self._last: TargetPose | None = None  # last found pose, kept through losses
        self._last_lines: tuple[Line, Line] | None = None  # its strings
        self._scores: list[tuple[float, float]] = []  # (X score, pose score) of the last found poses
        self._x_last = 0.0
        self._echo: StringEcho | None = None  # the tracked X's strings' echo (measured when detected)
        self._fit_excess_deg = 0.0  # how far from perpendicular the last fit's free directions were
        self._speckle = None  # (geometry key, SpeckleSize or None): measured once per stream geometry

    def reset(self) -> None:
        self._last = None
        self._last_lines = None
        self._scores = []
        self._lines = None
        self._history = []
        self._ever_found = False
        self.reinit_count = 0
        self._echo = None

    @property
    def string_echo(self) -> StringEcho | None:
        """The echo widths of the X found last (``calibration="measured"``; None before a detection)."""
        return self._echo

    # ------------------------------------------------------------------ public
    def detect(self, volume: Volume, *, exclude: InstrumentPose | None = None,
               roi_center_mm: np.ndarray | None = None, roi_radius_mm: float | None = None) -> TargetPose:
        """Search the whole volume, or a region of interest; ``exclude`` is the instrument's current pose.

        Parameters
        ----------
        volume : Volume
        exclude : InstrumentPose, optional
            The instrument's pose in this volume; its shaft is never taken for a string.
        roi_center_mm : (3,) array, optional
            Search only around this point (us frame, mm), e.g. where a surgeon pointed at the
            fiducial: the crossing must lie within ``roi_radius_mm`` of it.
        roi_radius_mm : float, optional
            Radius of that region (mm); default ``model.roi_radius_mm``.
        """
        sampler = self._prepare(volume, exclude)
        center, radius = self._roi(roi_center_mm, roi_radius_mm)
        pose = self._detect(sampler, volume.timestamp_s, exclude, "tracking", center=center, radius=radius)
        self._remember(pose)
        return pose

    def update(self, volume: Volume, *, exclude: InstrumentPose | None = None,
               roi_center_mm: np.ndarray | None = None, roi_radius_mm: float | None = None) -> TargetPose:
        """Search around the predicted position; detect again (``"reinitialized"``) when lost.

        While tracking, ``roi_center_mm`` / ``roi_radius_mm`` (as for :meth:`detect`) are
        ignored; when (re)detecting they restrict the search. The volume in which tracking
        fails is reported lost without a search (what failed the tests there, e.g. an
        instrument pose on a string, is still there; a detection costs ~10x a tracking
        step). Within ``model.memory_s`` of a loss the tracking search is tried again around
        the last pose, then detection within ``model.max_reacquire_mm`` of it; later (or
        with no pose yet) detection searches the whole volume.
        """
        sampler = self._prepare(volume, exclude)
        center, radius = self._roi(roi_center_mm, roi_radius_mm)
        if self._lines is not None:
            pose = self._track(sampler, volume.timestamp_s, exclude)
            self._remember(pose)
            return pose
        first = not self._ever_found
        if center is None and self._last is not None and \
                abs(volume.timestamp_s - self._last.timestamp_s) <= self.model.memory_s:
            # the target cannot have jumped far, nor turned much, since it was lost: first the
            # tracking search around where it was last seen, then detection in that region
            if self._last_lines is not None and self._lines is None:
                pose = self._track(sampler, volume.timestamp_s, exclude, lines=self._last_lines,
                                   last=self._last.position_mm, predicted=self._last.position_mm,
                                   status="reinitialized")
                if pose.found:
                    self.reinit_count += 1
                    self._remember(pose)
                    return pose
            center, radius = self._last.position_mm, self.model.max_reacquire_mm
        pose = self._detect(sampler, volume.timestamp_s, exclude, "tracking" if first else "reinitialized",
                            center=center, radius=radius)
        if pose.found and not first:
            self.reinit_count += 1
        self._remember(pose)
        return pose

    def _roi(self, center, radius):
        if center is None:
            if radius is not None:
                raise ValueError("roi_radius_mm needs roi_center_mm")
            return None, None
        c = np.asarray(center, dtype=float).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"roi_center_mm must be 3 finite numbers, got {center!r}")
        r = self.model.roi_radius_mm if radius is None else float(radius)
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"roi_radius_mm must be positive, got {radius}")
        return c, r

    # ----------------------------------------------------------------- stages
    def _prepare(self, volume, exclude) -> RadonSampler:
        check_tracking_volume(volume)
        if exclude is not None and not isinstance(exclude, InstrumentPose):
            raise TypeError(f"exclude must be an InstrumentPose or None, got {type(exclude).__name__}")
        vox = tracking_voxels(volume)  # other scalar types on the uint8 display scale
        return RadonSampler(volume, backend=self.backend, _voxels=vox, _ijk_from_us=volume.ijk_from_us)

    def _geometry(self, sampler, echo: StringEcho | None = None) -> _Geometry:
        """The PSF-dependent distances for ``echo`` (default: the tracked X's)."""
        echo = self._echo if echo is None else echo
        if echo is None or self.model.calibration == "thesis":
            return _Geometry.fixed(self.model)
        # one pooled voxel along the beam (+z): the X score's lattice samples the 2x pooled volume
        us_from_ijk = np.linalg.inv(sampler.ijk_from_us)
        pooled = 2.0 * float(np.sum(np.abs(us_from_ijk[2, :3])))
        return _Geometry.of(self.model, echo, pooled)

    def _measure_echo(self, sampler, a: Line, b: Line) -> StringEcho:
        """The :class:`StringEcho` of the pair (a, b), measured on the X itself.

        Across: along the four bisectors of the arms out of the crossing, a point at radius ``r``
        lies ``r / sqrt(2)`` from both strings and, out to ``sqrt(2)`` half string lengths,
        beside them rather than past their ends, so the mean bisector profile (the brightest
        sample within 1 mm of the X's plane, at each radius) is the string's echo across itself
        stretched by ``sqrt(2)`` (both strings add the same amount). A profile across one string
        would not do: the other string's echo lies along it. Along the normal: the mean profile on
        cross-sections of both strings 0.3 to 0.45 string lengths out of the crossing. Half widths
        at half height above the profiles' lowest values.
        """
        t1, t2, _ = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        x = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        da, db = a.direction / _norm(a.direction), b.direction / _norm(b.direction)
        n = _cross(da, db)
        n /= _norm(n)
        L = self.model.string_length_mm
        r = np.arange(0.0, 0.85 * L + 1e-9, 0.25)
        bis = np.array([da + db, da - db, -da + db, -da - db])
        bis /= np.linalg.norm(bis, axis=1, keepdims=True)
        u = np.arange(-1.0, 1.0 + 1e-9, 0.25)
        base = x[None] + u[:, None] * n[None]  # (len(u), 3)
        offs = (bis[:, None, :] * r[None, :, None]).reshape(-1, 3)
        diag = sampler.sample_offsets(base, offs).reshape(len(u), 4, len(r)).max(axis=0).mean(axis=0)
        across = _half_width(np.concatenate([diag[::-1], diag[1:]]), 0.25) / math.sqrt(2.0)
        s = np.arange(0.3 * L, 0.45 * L + 1e-9, 0.5)
        s = np.concatenate([-s, s])
        a_n = np.arange(-4.0, 4.0 + 1e-9, 0.1)
        axial, height = 0.0, math.inf
        for d in (da, db):
            prof = sampler.sample_offsets(x[None] + s[:, None] * d[None], a_n[:, None] * n[None]).mean(axis=0)
            axial = max(axial, _half_width(prof, 0.1))
            height = min(height, float(prof.max() - prof.min()))
        return self._psf_limited(sampler, StringEcho(across, axial, height), (da, db))

    def _psf_limited(self, sampler, echo: StringEcho, across_dirs) -> StringEcho:
        """``echo``, where it is wide, no wider across than the volume's own PSF allows: at most
        ``_HW50_PER_SPECKLE_SIGMA`` speckle PSF sigmas along the widest of ``across_dirs`` (tissue whose
        echoes cross, or lie beside a line, reads wide through a sharp PSF; a string's echo cannot).
        The model's ``string_echo_mm``, where given, replaces the widths."""
        if self.model.string_echo_mm is not None:
            return StringEcho(*self.model.string_echo_mm, echo.height)
        if not echo.wide(self.model):
            return echo
        speckle = self._speckle_psf(sampler)
        if speckle is None:
            return echo
        limit = _HW50_PER_SPECKLE_SIGMA * max(speckle.along(d) for d in across_dirs)
        return StringEcho(min(echo.across_mm, limit), echo.axial_mm, echo.height)

    def _speckle_psf(self, sampler):
        """The PSF measured from the volume's speckle (:func:`~echoguide.track.psf.estimate_psf`; None
        where it has too little), once per stream geometry (a scanner's PSF is steady)."""
        vol = sampler.volume
        key = (vol.voxels.shape, vol.us_from_ijk.tobytes())
        if self._speckle is None or self._speckle[0] != key:
            self._speckle = (key, estimate_psf(sampler.voxels, vol.spacing_mm))
        return self._speckle[1]

    def _line_echo(self, sampler, line: Line) -> StringEcho:
        """:meth:`_measure_echo` for one candidate line: cross-sections along its segment, across it
        (perpendicular to the beam) and toward the probe."""
        e1, e2 = perturbation_basis(line.direction)
        half = 0.4 * self.model.segment_length_mm
        s = np.arange(-half, half + 1e-9, 1.0)
        echo = StringEcho(*self._echo_widths(sampler, line.center_mm[None] + s[:, None] * line.direction[None],
                                             e2, e1))
        return self._psf_limited(sampler, echo, (e2,))

    def _echo_widths(self, sampler, bases: np.ndarray, w: np.ndarray, n: np.ndarray) -> tuple[float, float]:
        """Half widths at half height (mm) of the mean echo profiles across (``w``) and along (``n``) a
        string, on cross-sections through ``bases`` (k, 3)."""
        reach = 0.85 * self.model.string_length_mm
        b = np.arange(-reach, reach + 1e-9, 0.25)
        u = np.arange(-1.5, 1.5 + 1e-9, 0.3)
        grid = (u[:, None, None] * n[None, None] + b[None, :, None] * w[None, None]).reshape(-1, 3)
        prof_w = sampler.sample_offsets(bases, grid).reshape(len(bases), len(u), len(b)).max(axis=1).mean(axis=0)
        a = np.arange(-4.0, 4.0 + 1e-9, 0.1)
        prof_n = sampler.sample_offsets(bases, a[:, None] * n[None]).mean(axis=0)
        return _half_width(prof_w, 0.25), _half_width(prof_n, 0.1)

    def _remember(self, pose: TargetPose) -> None:
        if pose.found:
            self._last = pose
            self._last_lines = self._lines
            self._scores = (self._scores + [(self._x_last, pose.score)])[-self._score_memory:]
            self._ever_found = True
            self._history = (self._history + [(pose.timestamp_s, pose.position_mm)])[-2:]
        else:
            self._lines = None
            self._history = []

    def _is_instrument(self, sampler, line: Line, exclude: InstrumentPose | None, detecting: bool = False,
                       geo: _Geometry | None = None) -> bool:
        m = self.model
        geo = self._geometry(sampler) if geo is None else geo
        if exclude is not None and exclude.found:
            ang = math.degrees(math.acos(min(1.0, abs(float(np.dot(line.direction, exclude.direction))))))
            v = line.center_mm - exclude.tip_mm
            s = float(np.dot(v, exclude.direction))
            dist = _norm(v - s * exclude.direction)
            if ang < m.instrument_angle_deg and dist < geo.clearance + 2.0 and s > -m.string_length_mm:
                return True  # along the shaft
            if s > m.tip_margin_mm and dist < geo.clearance:
                return True  # on the shaft's body: its markers and rim make short ridges in any direction
            if detecting and _norm(v) < geo.clearance + 1.0:
                return True  # centred on the tip's echo (its end cap); a string touched by the tip is
                # still found through candidates centred elsewhere along it
        # shaft-like: a long ridge, or one that runs to the field's boundary
        return self._extent_mm(sampler, line, geo) > geo.max_extent

    def _instrument_reach(self, sampler, exclude: InstrumentPose) -> float:
        """How far (mm) the excluded instrument's echo reaches from its axis, across it: ``sqrt(2)``
        half widths at half height of its mean cross-section profile over its first 12 mm (as for
        a string: :class:`StringEcho`; the shaft's own radius is in it)."""
        d = exclude.direction / _norm(exclude.direction)
        e1, e2 = perturbation_basis(d)
        s = np.arange(2.0, 12.0 + 1e-9, 1.0)
        return math.sqrt(2.0) * self._echo_widths(sampler, exclude.tip_mm[None] + s[:, None] * d[None], e2, e1)[0]

    def _on_instrument(self, line: Line, exclude: InstrumentPose | None, geo: _Geometry) -> bool:
        """The geometric part of :meth:`_is_instrument` (along the excluded shaft, on its body, or
        centred on its tip's echo), without the extent test."""
        if exclude is None or not exclude.found:
            return False
        m = self.model
        ang = math.degrees(math.acos(min(1.0, abs(float(np.dot(line.direction, exclude.direction))))))
        v = line.center_mm - exclude.tip_mm
        s = float(np.dot(v, exclude.direction))
        dist = _norm(v - s * exclude.direction)
        return bool((ang < m.instrument_angle_deg and dist < geo.clearance + 2.0 and s > -m.string_length_mm)
                    or (s > m.tip_margin_mm and dist < geo.clearance) or _norm(v) < geo.clearance + 1.0)

    def _extent_mm(self, sampler, line: Line, geo: _Geometry | None = None) -> float:
        """Length of the ridge along the line through the segment (mm); inf if it runs to the field's edge
        (the voxel box's, or where the volume's source says so, the sector's).

        The side samples lie ``contrast_axial`` (+ 0.5 mm) toward / away from the probe and, with the
        fixed geometry, ``contrast_offset_across_mm`` (+ 0.5 mm) across. With a measured geometry
        only the samples along the beam: across a string, in the X's plane, lies the other string,
        whose echo is as wide as the lateral beam (a ridge that runs on in the plane is a surface,
        and reads long: shaft-like); a field edge within half a string length plus the echo's
        reach (+ 2 mm) of the centre then ends the ridge (a wide string's echo may be cut by it),
        and a ridge whose longer side reaches further than that is shaft-like (inf).
        """
        geo = self._geometry(sampler) if geo is None else geo
        step = 0.5
        s = np.arange(-60.0, 60.0 + step, step)
        pts = line.center_mm[None] + s[:, None] * line.direction[None]
        nz, ny, nx = sampler.voxels.shape
        ijk = sampler.to_ijk(pts)
        inside = np.all((ijk >= 0) & (ijk <= np.array([nx - 1, ny - 1, nz - 1])), axis=1)
        fov = sampler.volume.field_of_view if isinstance(sampler.volume, Volume) else None
        if self.model.calibration == "measured" and fov is not None and fov.half_angles_deg is not None:
            inside &= fov.contains(pts)  # a sector the source knows (an inferred one may be the echoes' extent)
        e1, e2 = perturbation_basis(line.direction)
        o1, o2 = geo.contrast_axial + 0.5, self.model.contrast_offset_across_mm + 0.5
        if geo.arms:  # measured: the sides along the beam only (across, in the X's plane, lies the other string)
            offs = np.stack([np.zeros(3), o1 * e1, -o1 * e1])
        else:
            offs = np.stack([np.zeros(3), o1 * e1, -o1 * e1, o2 * e2, -o2 * e2])  # the line, then its 4 sides
        vals = sampler.sample_offsets(line.center_mm[None] + offs, s[:, None] * line.direction[None])  # (5, s)
        q, side = vals[0], vals[1:].max(axis=0)
        ridge = np.convolve(q - side, np.ones(5) / 5, mode="same")  # 2.5 mm box: noise must not bridge gaps
        c0 = len(s) // 2
        # The ridge level: around the centre, or on either side of it when the centre sits on a
        # crossing (the other string lies beside it there, where the side samples fall).
        level = max(float(np.median(ridge[c0 - 6: c0 + 7])), float(np.median(ridge[c0 + 4: c0 + 11])),
                    float(np.median(ridge[c0 - 10: c0 - 3])))
        if level <= 0:
            return 0.0
        if geo.arms:
            # A string's echo reaches half its length plus the echo's reach (across) out of its centre;
            # a field edge closer than that may cut it. There the edge ends the ridge (it cannot tell a
            # string from a shaft coming in), samples past it reading 0.
            reach = 0.5 * self.model.string_length_mm + geo.contrast_across + 2.0
            inside = inside | self._edge_within(inside, s, reach)
        run = _sk.string_extent if sampler.backend == "numba" else _string_extent_python
        length = run(ridge, inside, 0.5 * level, c0, int(round(2.0 / step)), step)
        if geo.arms and math.isfinite(length):
            # A string crossed at its middle reaches about as far on both sides; a shaft crossed by a
            # marker band, or by a string, runs on to one side (to its handle) and stops at its tip.
            longer = max(_string_extent_python(ridge, inside, 0.5 * level, c0, int(round(2.0 / step)), step,
                                               side=side) for side in (-1, 1))
            if longer > reach:
                return math.inf
        return length

    @staticmethod
    def _edge_within(inside: np.ndarray, s: np.ndarray, reach: float) -> np.ndarray:
        """Bool (len(s),): True on the side(s) of the centre (``s == 0``) where the line leaves the field
        within ``reach`` (mm) of it."""
        out = np.zeros(len(s), dtype=bool)
        for side in (s > 0, s < 0):
            gone = side & (np.abs(s) <= reach) & ~inside
            if gone.any():
                out |= side
        return out

    def _detect(self, sampler, t_s, exclude, status, center=None, radius=None) -> TargetPose:
        """Detection: with the fixed geometry, then (``calibration="measured"``), where the echo is
        wide (:meth:`StringEcho.wide`: of the X found, or, when none was, of a candidate line), again
        with the measured one, whose result stands: where the strings image wider than the fixed
        side lines allow, the fixed tests cannot tell an X (their side lines lie within its echo)."""
        m = self.model
        found, wide_seen = self._detect_pass(sampler, t_s, exclude, status, center, radius, wide=False)
        if m.calibration == "measured":
            if found is not None:  # its own echo says whether the fixed tests could tell it
                wide_seen = self._measure_echo(sampler, *found[1]).wide(m)
            if wide_seen:
                found = self._detect_pass(sampler, t_s, exclude, status, center, radius, wide=True)[0]
        if found is None:
            return TargetPose("lost", float(t_s))
        pose, (a, b), x_score, self._echo = found
        self._lines = (a, b)
        self._x_last = x_score
        return pose

    def _detect_pass(self, sampler, t_s, exclude, status, center, radius, *, wide: bool):
        """One detection pass: ((pose, lines, X score, echo or None) or None, whether a candidate line
        had a wide echo). ``wide=False``: the fixed geometry (the thesis' way, as tuned on a sharp PSF);
        ``wide=True``: each candidate line also tested with the side lines of its own echo, the
        instrument's candidates dropped as far as its echo reaches, and each pair levelled, turned,
        fitted and tested with the measured geometry (:meth:`_wide_pair`)."""
        m = self.model
        L = m.segment_length_mm
        measured = m.calibration == "measured"
        fixed = _Geometry.fixed(m)
        if center is not None:
            # pool only what the candidates, their partners and the refinement can reach
            reach = radius + 1.5 * m.string_length_mm + 6.0
            sampler.restrict_coarse(center - reach, center + reach)
            cands = coarse_candidates(sampler, L, max_keep=m.detect_candidates * (3 if wide else 1),
                                      ridge_offset_mm=2.0, ridge_offset_across_mm=self._coarse_across_mm(),
                                      center_mm=center, radius_mm=radius + 0.5 * m.string_length_mm)
        else:
            cands = coarse_candidates(sampler, L, max_keep=m.detect_candidates * (3 if wide else 1),
                                      ridge_offset_mm=2.0, ridge_offset_across_mm=self._coarse_across_mm())
        if wide and exclude is not None and exclude.found:
            # The instrument's echo (its shaft, markers and tip) spreads with the PSF into many candidates
            # around it, which would crowd the strings out: those along or on it, as far as its own echo
            # reaches, go first (they would be rejected as the instrument), and the strongest others are kept.
            clear = dataclasses.replace(fixed, clearance=max(fixed.clearance, self._instrument_reach(sampler, exclude)))
            cands = [c for c in cands if not self._on_instrument(c, exclude, clear)]
        cands = cands[:m.detect_candidates]
        contrast: dict[int, float] = {}
        instrument: dict[int, bool] = {}
        geos: dict[int, _Geometry] = {}  # each candidate line's, from its own echo (wide pass)

        def is_instrument(line: Line) -> bool:  # checked once per line, and only when needed
            if id(line) not in instrument:
                instrument[id(line)] = self._is_instrument(sampler, line, exclude, True, geos.get(id(line), fixed))
            return instrument[id(line)]

        lines, wide_seen = [], False
        for c in cands:
            r = refine_line(sampler, c, L, self._levels)
            if measured and (wide or not wide_seen):
                echo = self._line_echo(sampler, r)
                wide_seen = wide_seen or echo.wide(m)
            geos[id(r)] = self._geometry(sampler, echo) if wide else fixed
            # a wide line is tested with its own side lines as well as with the fixed ones
            contrast[id(r)] = max(self._contrast(sampler, r, fixed), self._contrast(sampler, r, geos[id(r)])
                                  if geos[id(r)].arms else -math.inf)
            if contrast[id(r)] >= m.min_contrast:
                lines.append(r)
        pairs = [(a, b) for a, b in itertools.combinations(lines, 2) if self._pair_geometry(a, b) is not None]
        for r in lines[:self._partner_lines]:  # one string among the candidates is enough: look for its partner
            if is_instrument(r):
                continue
            for geo_r in ((fixed, geos[id(r)]) if geos[id(r)].arms else (fixed,)):
                for p in self._partners(sampler, r, geo_r):
                    geos[id(p)] = geo_r
                    contrast[id(p)] = self._contrast(sampler, p, geo_r)
                    if contrast[id(p)] >= m.min_contrast and self._pair_geometry(r, p) is not None:
                        pairs.append((r, p))
        # Strongest pairs first (by the weaker string's contrast); polishing and checking a pair
        # is the expensive part, so stop after a few pairs have passed or many have been tried.
        pairs.sort(key=lambda ab: -min(contrast[id(ab[0])], contrast[id(ab[1])]))
        best, tried, passed = None, 0, 0
        for a, b in pairs:
            if tried >= self._max_polished_pairs or passed >= self._enough_pairs:
                break
            if is_instrument(a) or is_instrument(b):
                continue
            tried += 1
            if wide:
                found = self._wide_pair(sampler, a, b, t_s, status, exclude, geos.get(id(a), fixed), center, radius)
            else:
                found = self._fixed_pair(sampler, a, b, t_s, status, exclude, center, radius)
            if found is None:
                continue
            passed += 1
            if best is None or found[0].score > best[0].score:
                best = found
        if best is None or wide:
            return best, wide_seen
        # Polish the winning pair once more as tracking would (fine local search, crossing-centred refit).
        a, b = (refine_line(sampler, x, L, self._track_levels) for x in best[1])
        a, b = self._polish(sampler, a, b, exclude)
        pose = self._pair_pose(sampler, a, b, t_s, status)
        x_score = None if pose is None else self._x_score(sampler, pose)
        if pose is None or pose.score < m.min_contrast or not (
                self._detectable(sampler, a, exclude) and self._detectable(sampler, b, exclude)) or \
                x_score < m.min_x_score:
            return best, wide_seen
        return (pose, (a, b), x_score, None), wide_seen

    def _fixed_pair(self, sampler, a, b, t_s, status, exclude, center, radius):
        """A detected pair polished and tested with the fixed geometry: (pose, lines, X score, None) or None."""
        m = self.model
        a2, b2 = self._polish(sampler, a, b, exclude)
        pose = self._pair_pose(sampler, a2, b2, t_s, status)
        if pose is None or pose.score < m.min_contrast:
            return None
        if center is not None and float(np.linalg.norm(pose.position_mm - center)) > radius:
            return None
        if not (self._detectable(sampler, a2, exclude) and self._detectable(sampler, b2, exclude)):
            return None
        x_score = self._x_score(sampler, pose)
        if x_score < m.min_x_score:
            return None
        return pose, (a2, b2), x_score, None

    def _wide_pair(self, sampler, a, b, t_s, status, exclude, geo_line, center, radius):
        """A detected pair whose echo is wide: levelled and turned (:meth:`_centre_pair`), fitted twice
        (:meth:`_fit_pair`, the second time with the echo measured on the fitted strings), then tested
        with the measured geometry: (pose, lines, X score, echo) or None."""
        m = self.model
        a2, b2 = self._centre_pair(sampler, a, b, self._unshadowed(exclude, geo_line))
        echo = self._measure_echo(sampler, a2, b2)
        geo = self._geometry(sampler, echo)
        for _ in range(2):
            a2, b2 = self._fit_pair(sampler, a2, b2, geo, exclude)
            echo = self._measure_echo(sampler, a2, b2)
            geo = self._geometry(sampler, echo)
        if self._fit_excess_deg > m.perpendicular_tol_deg or not geo.arms:
            return None
        pose = self._pair_pose(sampler, a2, b2, t_s, status, geo)
        if pose is None or pose.score < m.min_contrast * geo.scale:
            return None
        if center is not None and float(np.linalg.norm(pose.position_mm - center)) > radius:
            return None
        if not (self._detectable(sampler, a2, exclude, geo) and self._detectable(sampler, b2, exclude, geo)):
            return None
        x_score = self._x_score(sampler, pose, geo)
        if x_score < m.min_x_score * geo.scale:
            return None
        return pose, (a2, b2), x_score, echo

    def _x_score(self, sampler, pose: TargetPose, geo: _Geometry | None = None) -> float:
        """The tracking score (see :meth:`_lattice_search`) of the X at ``pose``, best within 1.5 mm.

        Tissue edges that happen to cross (on the atrial wall, say) lie on a surface, which
        lights the side lines off the X's plane: their score is near zero, a string X's is not.
        Sampled on a sampler of its own, whose pooled region it may restrict.
        """
        own = RadonSampler(sampler.volume, backend=sampler.backend, _voxels=sampler.voxels,
                           _ijk_from_us=sampler.ijk_from_us)
        return self._lattice_search(own, pose.position_mm, pose.direction1, pose.direction2, radius_mm=1.5,
                                    geo=geo)[1]

    def _detectable(self, sampler, line: Line, exclude, geo: _Geometry | None = None) -> bool:
        """A detected, crossing-centred string: not the instrument, and a ridge at least
        ``min_string_extent_mm`` long.

        (A marker band across the shaft is a short, bright ridge; with the instrument lost
        it and the shaft would otherwise make an X.) The tip may touch the crossing: the
        tip-echo test of the candidates does not apply here.
        """
        if self._is_instrument(sampler, line, exclude, geo=geo):
            return False
        return self._extent_mm(sampler, line, geo) >= self.model.min_string_extent_mm

    def _partners(self, sampler, line: Line, geo: _Geometry | None = None, n_keep: int = 1) -> list[Line]:
        """The best lines perpendicular to ``line`` that cross it near its centre (refined).

        Every direction perpendicular to the axis (``partner_step_deg`` apart) at crossings
        every 1.5 mm within half a string length of the centre, ranked by ridge contrast
        on the pooled volume (side lines from ``geo``, the candidate's echo); the ``n_keep`` best
        distinct ones are refined.
        """
        geo = _Geometry.fixed(self.model) if geo is None else geo
        m = self.model
        L = m.segment_length_mm
        coarse = sampler.coarse()
        e1, e2 = perturbation_basis(line.direction)
        psi = np.radians(np.arange(0.0, 180.0, m.partner_step_deg))
        dirs = np.cos(psi)[:, None] * e1[None] + np.sin(psi)[:, None] * e2[None]
        half = 0.5 * m.string_length_mm
        t = np.arange(-half, half + 1e-9, 1.5)
        cents = np.repeat(line.center_mm[None] + t[:, None] * line.direction[None], len(dirs), axis=0)
        ds = np.tile(dirs, (len(t), 1))
        vals = coarse.segment_means(cents, ds, L, 1.5)
        ridge = ridge_contrast(coarse, cents, ds, vals, L, offset_mm=geo.contrast_axial, step_mm=1.5,
                               offset_across_mm=self._coarse_across_mm(geo))
        out: list[Line] = []
        for i in np.argsort(-ridge):
            if len(out) >= n_keep or ridge[i] < 0.5 * m.min_contrast:
                break
            cand = Line(cents[i], ds[i], float(vals[i]))
            if any(abs(float(np.dot(cand.direction, o.direction))) > math.cos(math.radians(20.0)) for o in out):
                continue
            out.append(refine_line(sampler, cand, L, self._levels))
        return out

    def _coarse_across_mm(self, geo: _Geometry | None = None) -> float:
        """Across offset of the side lines on the pooled volume (its ridges are ~1 mm wider)."""
        return (self.model.contrast_offset_across_mm if geo is None else geo.contrast_across) + 1.0

    def _predicted(self, t_s: float) -> np.ndarray:
        p1 = self._history[-1][1]
        if len(self._history) == 2:
            (t0, p0), (t1, _) = self._history
            if t1 > t0:
                return p1 + self.model.prediction_gain * (p1 - p0) * (t_s - t1) / (t1 - t0)
        return p1

    def _lattice_search(self, sampler, centre: np.ndarray, d1: np.ndarray, d2: np.ndarray,
                        radius_mm: float | None = None, geo: _Geometry | None = None) -> tuple[np.ndarray, float]:
        """Translation of the X (mm, us frame) from ``centre`` that maximises its X score, and the score.

        The pooled volume is sampled once on an oblique lattice spanned by the two string
        directions ``d1``, ``d2`` (step ``search_step_mm``) and the normal (half that step),
        wide enough for every translation within ``radius_mm`` (default ``search_radius_mm``)
        plus the strings and their side lines; cumulative sums along the string axes then give,
        for every lattice translation at once, the mean of each string arm (one lattice step
        to ~``string_length_mm / 2 - 1`` out of the crossing), of the lines ``normal_offset_mm``
        off the X's plane beside each string, and of the lines ``side_offset_mm`` beside each
        string in the plane, past the other string (its echo is as wide as the beam). Score
        (grey levels): the weakest arm minus the brightest side line. A compact blob (a marker,
        the tip) lights at most the arms it lies on, a tissue surface its side lines. The
        maximum is refined by a parabola on each lattice axis. ``geo`` (default: the tracked X's)
        sets the side lines' offsets (``side``, ``normal``).
        """
        m = self.model
        geo = self._geometry(sampler) if geo is None else geo
        h = m.search_step_mm
        hn = 0.5 * h
        n = _cross(d1, d2)
        n /= _norm(n)
        radius = m.search_radius_mm if radius_mm is None else radius_mm
        R = max(1, round(radius / h))
        Rn = max(1, round(radius / hn))
        w = max(2, round((0.5 * m.string_length_mm - 1.0) / h))  # arm reach, lattice steps
        q = max(1, round(geo.side / h))
        qn = max(1, round(geo.normal / hn))
        A = R + max(w, q)
        Cn = Rn + qn
        ia = np.arange(-A, A + 1) * h
        ic = np.arange(-Cn, Cn + 1) * hn
        na, nc = len(ia), len(ic)
        reach = A * h * (np.abs(d1) + np.abs(d2)) + Cn * hn * np.abs(n) + 1.0
        sampler.restrict_coarse(centre - reach, centre + reach)
        coarse = sampler.coarse()
        # the lattice straight in the pooled volume's index space (one affine map, not one per point)
        c_ijk = coarse.to_ijk(centre[None])[0]
        a1, a2, a3 = coarse.vectors_to_ijk(np.stack([d1, d2, n]))
        plane = (c_ijk + ia[:, None] * a1)[:, None] + (ia[:, None] * a2)[None]  # (na, na, 3)
        ijk = (plane[:, :, None] + (ic[:, None] * a3)[None, None]).reshape(-1, 3)
        G = _sample_ijk(coarse, ijk).reshape(na, na, nc)
        c0 = np.zeros((na + 1, na, nc))  # cumulative sums along each string, with a leading 0
        np.cumsum(G, axis=0, out=c0[1:])
        c1 = np.zeros((na, na + 1, nc))
        np.cumsum(G, axis=1, out=c1[:, 1:])

        def mean0(lo, hi, dj=0, dk=0):
            """Mean of G along string 1 over lattice offsets lo..hi, for every translation."""
            j, k = slice(A - R + dj, A + R + 1 + dj), slice(Cn - Rn + dk, Cn + Rn + 1 + dk)
            return (c0[A - R + hi + 1:A + R + hi + 2, j, k] - c0[A - R + lo:A + R + lo + 1, j, k]) / (hi - lo + 1)

        def mean1(lo, hi, di=0, dk=0):
            i, k = slice(A - R + di, A + R + 1 + di), slice(Cn - Rn + dk, Cn + Rn + 1 + dk)
            return (c1[i, A - R + hi + 1:A + R + hi + 2, k] - c1[i, A - R + lo:A + R + lo + 1, k]) / (hi - lo + 1)

        g = 1  # the arms start one lattice step out of the crossing
        g2 = max(g, round(0.5 * geo.side / h))  # in-plane side lines skip the other string
        sides = functools.reduce(np.maximum, (
            mean0(g2, w, q), mean0(-w, -g2, q), mean0(g2, w, -q), mean0(-w, -g2, -q),
            mean0(-w, w, 0, qn), mean0(-w, w, 0, -qn),
            mean1(g2, w, q), mean1(-w, -g2, q), mean1(g2, w, -q), mean1(-w, -g2, -q),
            mean1(-w, w, 0, qn), mean1(-w, w, 0, -qn)))
        # each arm of each string on its own: a compact bright blob (a marker, the tip) lights at most
        # the arms it lies on, a string all four
        arms = functools.reduce(np.minimum, (mean0(g, w), mean0(-w, -g), mean1(g, w), mean1(-w, -g)))
        score = arms - sides
        idx = np.array(np.unravel_index(int(np.argmax(score)), score.shape))
        frac = np.zeros(3)
        for ax in range(3):
            if 0 < idx[ax] < score.shape[ax] - 1:
                lo, hi = idx.copy(), idx.copy()
                lo[ax] -= 1
                hi[ax] += 1
                frac[ax] = _parabolic_offset(score[tuple(lo)], score[tuple(idx)], score[tuple(hi)])
        s = idx + frac - np.array([R, R, Rn])
        return s[0] * h * d1 + s[1] * h * d2 + s[2] * hn * n, float(score[tuple(idx)])

    def _track(self, sampler, t_s, exclude, *, lines=None, last=None, predicted=None,
               status: str = "tracking") -> TargetPose:
        """Lattice search + local refinement from ``lines`` (default: the current pair) whose
        crossing was at ``last``, around ``predicted`` (default: from the last two poses).

        ``calibration="measured"``: the shifted pair is fitted by :meth:`_fit_pair` (the two-line
        fit over the whole X, windows from the echo measured at detection) and then tested;
        ``"thesis"``: each string is refined by a local Radon search, tested, then polished.
        """
        m = self.model
        L = m.segment_length_mm
        a, b = self._lines if lines is None else lines
        last = self._history[-1][1] if last is None else last
        predicted = self._predicted(t_s) if predicted is None else predicted
        geo = self._geometry(sampler)
        # Translate the whole X on a lattice around the prediction: both strings move together.
        shift, score = self._lattice_search(sampler, predicted, a.direction, b.direction, geo=geo)
        min_x, min_c = m.track_min_x_score * geo.scale, m.track_min_contrast * geo.scale
        if self._scores:  # the X scores about the same from one volume to the next: a collapse is a loss
            min_x = max(min_x, m.track_relative * float(np.median([x for x, _ in self._scores])))
            min_c = max(min_c, m.track_relative * float(np.median([c for _, c in self._scores])))
        if score < min_x:
            return TargetPose("lost", float(t_s))
        offset = predicted + shift - last
        moved_a = Line(a.center_mm + offset, a.direction, -math.inf)
        moved_b = Line(b.center_mm + offset, b.direction, -math.inf)
        if geo.arms:  # a wide X (measured at detection)
            ra, rb = self._fit_pair(sampler, moved_a, moved_b, geo, exclude)
            if self._fit_excess_deg > m.perpendicular_tol_deg or self._pair_geometry(ra, rb) is None:
                return TargetPose("lost", float(t_s))
            if self._is_instrument(sampler, ra, exclude, geo=geo) or self._is_instrument(sampler, rb, exclude, geo=geo):
                return TargetPose("lost", float(t_s))
        else:
            ra = refine_line(sampler, moved_a, L, self._track_levels)
            rb = refine_line(sampler, moved_b, L, self._track_levels)
            if float(np.min(self._contrasts(sampler, ra, rb))) < min_c or self._pair_geometry(ra, rb) is None:
                return TargetPose("lost", float(t_s))
            if self._is_instrument(sampler, ra, exclude) or self._is_instrument(sampler, rb, exclude):
                return TargetPose("lost", float(t_s))
            ra, rb = self._polish(sampler, ra, rb, exclude)
        pose = self._pair_pose(sampler, ra, rb, t_s, status, geo)
        if pose is None or pose.score < min_c:
            return TargetPose("lost", float(t_s))
        self._lines = (ra, rb)
        self._x_last = score
        return pose

    def _ridge(self, sampler, centers, directions, values, length_mm: float, step_mm: float = 0.5,
               geo: _Geometry | None = None) -> np.ndarray:
        """Segment values minus the brightest of four parallel segments beside them, (N,).

        As :func:`~echoguide.track.search.ridge_contrast`, but the side segments lie
        ``contrast_offset_mm`` toward / away from the probe and ``contrast_offset_across_mm``
        across: a thin string is sharp along the beam (the pulse length) but as wide as the
        lateral / elevation beam across it, and log compression widens its grey-level profile
        further, so at 2 mm across the string's own echo is still ~3/4 of its peak grey level.
        ``geo`` (default: fixed) sets the offsets (``contrast_axial``, ``contrast_across``).
        """
        geo = _Geometry.fixed(self.model) if geo is None else geo
        e1, e2 = perturbation_bases(directions)
        o1, o2 = geo.contrast_axial, geo.contrast_across
        offs = np.concatenate([centers + o1 * e1, centers - o1 * e1, centers + o2 * e2, centers - o2 * e2])
        side = sampler.segment_means(offs, np.tile(directions, (4, 1)), length_mm, step_mm).reshape(4, len(centers))
        return values - side.max(axis=0)

    def _contrasts(self, sampler, a: Line, b: Line, geo: _Geometry | None = None) -> np.ndarray:
        """Ridge contrast of the two strings of a pair, (2,): of the segments through them
        (:meth:`_contrast`), or, where ``geo.arms``, of the weaker of each string's two arms.

        An arm runs from 1 mm out of the crossing to 0.5 mm short of the string's end; its side
        lines (``geo.contrast_axial`` along the beam, ``geo.contrast_across`` across in the X's
        plane) then run beside the other string's arms rather than across its echo.
        """
        geo = _Geometry.fixed(self.model) if geo is None else geo
        if not geo.arms:
            return self._ridge(sampler, np.array([a.center_mm, b.center_mm]), np.array([a.direction, b.direction]),
                               np.array([a.value, b.value]), self.model.segment_length_mm, geo=geo)
        t1, t2, _ = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        x = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        lo, hi = 1.0, 0.5 * self.model.string_length_mm - 0.5
        length, mid = hi - lo, 0.5 * (lo + hi)
        dirs = np.array([a.direction, a.direction, b.direction, b.direction])
        centers = x[None] + mid * np.array([1.0, -1.0, 1.0, -1.0])[:, None] * dirs
        values = sampler.segment_means(centers, dirs, length, 0.5)
        arms = self._ridge(sampler, centers, dirs, values, length, geo=geo)
        return np.array([min(arms[0], arms[1]), min(arms[2], arms[3])])

    def _contrast(self, sampler, line: Line, geo: _Geometry | None = None) -> float:
        return float(self._ridge(sampler, line.center_mm[None], line.direction[None], np.array([line.value]),
                                 self.model.segment_length_mm, geo=geo)[0])

    def _unshadowed(self, exclude: InstrumentPose | None, geo: _Geometry | None = None):
        """Mask function: True for points neither under the excluded shaft (beams along +z of the
        us frame) nor next to the instrument.

        A string's cross-sections in the shaft's acoustic shadow, or within a
        PSF width of its edge, are dimmed on one side, which would skew their
        ridge centres; those within ``instrument_clearance_mm`` of the shaft or
        its tip (which may touch the crossing) see its echo beside the string's.
        The fit leaves them out.
        """
        if exclude is None or not exclude.found:
            return None
        tip, d = exclude.tip_mm, exclude.direction
        geo = _Geometry.fixed(self.model) if geo is None else geo
        reach = geo.shadow
        clearance = geo.clearance

        def keep(points: np.ndarray) -> np.ndarray:
            # closest approach between the vertical beam through each point and the shaft axis
            dz = np.array([0.0, 0.0, 1.0])
            w = points - tip[None]
            b = float(d @ dz)
            den = max(1.0 - b * b, 1e-9)
            wd, wz = w @ d, w @ dz
            t_beam = (b * wd - wz) / den  # along the beam from the point (negative: above it)
            s_axis = (wd - b * wz) / den
            x = w + t_beam[:, None] * dz[None] - s_axis[:, None] * d[None]
            gap = np.sqrt(np.add.reduce(x * x, axis=1))  # np.linalg.norm(x, axis=1), fewer calls
            shadowed = (gap < reach) & (s_axis > 0.0) & (t_beam < 0.0)
            along = np.maximum(wd, 0.0)  # the tip's end, then the shaft
            x = w - along[:, None] * d[None]
            near = np.sqrt(np.add.reduce(x * x, axis=1)) < clearance
            return ~(shadowed | near)

        return keep

    def _polish(self, sampler, a: Line, b: Line, exclude: InstrumentPose | None = None) -> tuple[Line, Line]:
        """Centre both segments on the crossing and refit each string's axis by its ridge centres.

        A short segment is a weak direction estimate, more so when it slides off
        the end of its string; the ridge-centre fit over the whole string
        (+-``string_length_mm / 2`` around the crossing, MAD-trimmed so the other
        string's crossing does not pull it) is sub-degree.
        """
        half = 0.5 * self.model.string_length_mm - 0.5
        out = []
        for this, other in ((a, b), (b, a)):
            t1, _, _ = _closest_points(this.center_mm, this.direction, other.center_mm, other.direction)
            centre = this.center_mm + t1 * this.direction
            fit = fit_ridge_line(sampler, centre, this.direction, -half, half, half_width_mm=2.0, step_mm=0.75,
                                 use_slice=self._unshadowed(exclude))
            if fit is None or float(np.dot(fit.direction, this.direction)) < math.cos(math.radians(20.0)):
                out.append(Line(centre, this.direction, this.value))
            else:
                out.append(Line(fit.center_mm, fit.direction, this.value))
        return out[0], out[1]

    def _centre_pair(self, sampler, a: Line, b: Line, keep=None) -> tuple[Line, Line]:
        """A detected pair made an X before it is fitted: put in the plane of its echo
        (:meth:`_level_pair`) and turned in it (:meth:`_turn_in_plane`)."""
        return self._turn_in_plane(sampler, *self._level_pair(sampler, a, b), keep=keep)

    def _level_pair(self, sampler, a: Line, b: Line, iterations: int = 2) -> tuple[Line, Line]:
        """The pair (a, b) tilted, about its crossing, into the plane of the echo around it.

        Two Radon segments inside a wide, blurred X span its plane loosely (their directions are
        off by tens of degrees, and so is their cross product); the X's echo, though, is sharp
        along the beam and wide across it: a thin patch. On a grid of the pair's plane (out to
        0.85 string lengths), each point takes the position of its brightest sample within 4 mm
        along the normal, weighted by its level above the neighbourhood's median; the weighted
        least-squares plane through those points is the X's.
        """
        t1, t2, _ = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        x = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        n = _cross(a.direction, b.direction)
        n /= _norm(n)
        half = 0.85 * self.model.string_length_mm
        g = np.arange(-half, half + 1e-9, 1.0)
        w = np.arange(-4.0, 4.0 + 1e-9, 0.25)
        for _ in range(iterations):
            e1, e2 = perturbation_basis(n)
            uu, vv = (m.ravel() for m in np.meshgrid(g, g, indexing="ij"))
            plane = x[None] + uu[:, None] * e1[None] + vv[:, None] * e2[None]
            G = sampler.sample_offsets(plane, w[:, None] * n[None])
            k = np.argmax(G, axis=1)
            wt = np.clip(G[np.arange(len(G)), k] - float(np.median(G)), 0.0, None)
            if not wt.sum() > 0:
                break
            P = plane + w[k][:, None] * n[None]
            c = (wt @ P) / wt.sum()
            q = P - c
            new = np.linalg.eigh((q * wt[:, None]).T @ q)[1][:, 0]
            n = new if float(new @ n) >= 0 else -new
            x = x + float((c - x) @ n) * n  # onto the plane
        da = a.direction - float(a.direction @ n) * n
        db = b.direction - float(b.direction @ n) * n
        return Line(x, da / _norm(da), a.value), Line(x, db / _norm(db), b.value)

    def _turn_in_plane(self, sampler, a: Line, b: Line, step_deg: float = 3.0,
                       keep=None) -> tuple[Line, Line]:
        """The pair (a, b) turned about its normal, through its crossing, to where it scores most as an X.

        A wide lateral PSF blurs the X into a four-lobed patch in which a Radon segment's
        direction is loose (tens of degrees); the lobes are not: the four arms (1 mm out of the
        crossing to 0.5 mm short of the strings' ends) are brighter than the four bisectors
        between them. Every in-plane turn over 90 degrees (the X's symmetry) in ``step_deg``
        steps is scored by its weakest arm's mean minus its brightest bisector's (each sample
        the brightest within 1 mm of the plane; samples that ``keep`` (see :meth:`_unshadowed`)
        rejects, by the excluded instrument, left out), and the best is kept.
        """
        t1, t2, _ = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        x = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        da = a.direction / _norm(a.direction)
        psi = np.radians(np.arange(0.0, 90.0, step_deg))
        score, rays = self._arms_over_bisectors(sampler, x, da, b.direction, psi, keep)
        k = int(np.argmax(score))
        d1, d2 = rays[k, 0], rays[k, 2]
        if float(d1 @ da) < 0:
            d1 = -d1
        if float(d2 @ b.direction) < 0:
            d2 = -d2
        return Line(x, d1, a.value), Line(x, d2, b.value)

    def _arms_over_bisectors(self, sampler, x, d1, d2, psi, keep=None):
        """(turns,) weakest arm's mean minus brightest bisector's (grey levels) of the X at ``x`` spanned by
        ``d1``, ``d2``, turned by each of ``psi`` (rad) about its normal; and the (turns, 8, 3) rays (arms
        at 0, 90, 180, 270 degrees, bisectors between), see :meth:`_turn_in_plane`."""
        n = _cross(d1, d2)
        n /= _norm(n)
        e2 = _cross(n, d1)
        half = 0.5 * self.model.string_length_mm
        r = np.arange(1.0, half - 0.5 + 1e-9, 0.5)
        ang = psi[:, None] + np.radians(np.arange(0.0, 360.0, 45.0))[None]  # (turns, 8)
        rays = np.cos(ang)[..., None] * d1 + np.sin(ang)[..., None] * e2  # (turns, 8, 3)
        u = np.arange(-1.0, 1.0 + 1e-9, 0.25)
        offs = (rays[:, :, None, :] * r[None, None, :, None]).reshape(-1, 3)
        vals = sampler.sample_offsets(x[None] + u[:, None] * n[None], offs).max(axis=0)
        if keep is None:
            means = vals.reshape(len(psi), 8, len(r)).mean(axis=2)
        else:
            ok = keep(x[None] + offs).reshape(len(psi), 8, len(r))
            means = (np.where(ok, vals.reshape(ok.shape), 0.0).sum(axis=2) / np.maximum(ok.sum(axis=2), 1))
        return means[:, 0::2].min(axis=1) - means[:, 1::2].max(axis=1), rays

    def _fit_pair(self, sampler, a: Line, b: Line, geo: _Geometry, exclude: InstrumentPose | None = None,
                  passes: int = 2) -> tuple[Line, Line]:
        """:meth:`_fit_pair_once`, ``passes`` times: each pass samples the X in the frame of the last."""
        for _ in range(passes):
            a, b = self._fit_pair_once(sampler, a, b, geo, exclude)
        return a, b

    def _fit_pair_once(self, sampler, a: Line, b: Line, geo: _Geometry, exclude: InstrumentPose | None = None,
                       iterations: int = 6) -> tuple[Line, Line]:
        """Both strings refitted together: weighted total-least-squares lines through the X's whole echo.

        The X's neighbourhood is sampled once, in the frame of the pair (a, b): on a grid of the X's
        plane, every point within ``geo.fit_radius`` of either string (the string's whole echo,
        down to the background), out to that reach past the strings' ends; along the normal,
        within ``geo.contrast_axial`` (at least 1.5 mm) of the plane, where each grid point takes
        its brightest sample (a parabolic peak: the strings are sharp along the beam). Each point
        weighs its grey level above the neighbourhood's median (a log-compressed echo: a speckle
        grain's weight grows with its level in dB, not its power, so the few bright grains of a
        string do not pull its line). Then, alternately, every
        sample is shared between the two lines by a Gaussian of its distance to each (sigma
        ``fit_radius / 2.5``, so that the crossing, where both strings' echoes overlap, is split
        between them) and each line is refitted through its share (within ``fit_radius`` of it
        and half a string length plus that sigma of the crossing), then both lines are turned to
        the nearest perpendicular pair (the X's design; their free directions' excess over 90
        degrees is kept in ``_fit_excess_deg`` for the pair tests). Samples within the fixed
        ``instrument_clearance_mm`` of the excluded instrument are left out. The lines' values are
        their segment means.
        """
        m = self.model
        half_len = 0.5 * m.string_length_mm
        R = geo.fit_radius
        sig = R / 2.5
        t1, t2, _ = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        x = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        da = a.direction / _norm(a.direction)
        n = _cross(da, b.direction)
        n /= _norm(n)
        e2 = _cross(n, da)
        h = max(0.1 * R, min(0.5, 0.2 * R))  # a tenth of the echo's reach (0.5 mm for a sharp PSF's)
        g = np.arange(-(half_len + R), half_len + R + 1e-9, h)
        uu, vv = np.meshgrid(g, g, indexing="ij")
        plus = (np.abs(uu) <= R) | (np.abs(vv) <= R)
        uu, vv = uu[plus], vv[plus]
        reach_n = max(1.5, geo.contrast_axial)
        w = np.arange(-reach_n, reach_n + 1e-9, 0.25)
        plane = x[None] + uu[:, None] * da[None] + vv[:, None] * e2[None]
        G = sampler.sample_offsets(plane, w[:, None] * n[None])  # (cells, len(w)): along the normal
        # each cell's echo: its brightest sample along the normal (parabolic peak), weighted by its level
        k = np.clip(np.argmax(G, axis=1), 1, len(w) - 2)
        rows = np.arange(len(G))
        fm, f0, fp = G[rows, k - 1], G[rows, k], G[rows, k + 1]
        den = fm - 2.0 * f0 + fp
        frac = np.where(den < 0, np.clip(0.5 * (fm - fp) / np.where(den < 0, den, -1.0), -0.5, 0.5), 0.0)
        P = plane + ((w[k] + frac * (w[1] - w[0]))[:, None] * n[None])
        intensity = np.clip(f0 - float(np.median(G)), 0.0, None)
        # only the instrument's own echo is left out, as far as a sharp PSF's (its shadow dims the X's
        # samples there, but leaving them out would not make the rest symmetric)
        keep = self._unshadowed(exclude, dataclasses.replace(_Geometry.fixed(self.model), shadow=0.0))
        if keep is not None:
            intensity = np.where(keep(P), intensity, 0.0)
        lines = [(x, da), (x, b.direction / _norm(b.direction))]
        for _ in range(iterations):
            (ca, dla), (cb, dlb) = lines
            qa, qb = P - ca, P - cb
            ta, tb = qa @ dla, qb @ dlb
            dist_a = np.einsum("ij,ij->i", qa, qa) - ta * ta
            dist_b = np.einsum("ij,ij->i", qb, qb) - tb * tb
            ra = np.exp(-0.5 * dist_a / (sig * sig))
            rb = np.exp(-0.5 * dist_b / (sig * sig))
            share = ra / np.maximum(ra + rb, 1e-300)
            s1, s2, _ = _closest_points(ca, dla, cb, dlb)
            xc = 0.5 * ((ca + s1 * dla) + (cb + s2 * dlb))
            along_a, along_b = np.abs((P - xc) @ dla), np.abs((P - xc) @ dlb)
            wa = intensity * share * ((dist_a < R * R) & (along_a < half_len + sig))
            wb = intensity * (1.0 - share) * ((dist_b < R * R) & (along_b < half_len + sig))
            new = []
            for wt, (c0, d0) in ((wa, lines[0]), (wb, lines[1])):
                tot = float(wt.sum())
                if not tot > 0:
                    return a, b
                c = (wt @ P) / tot
                q = P - c
                cov = (q * wt[:, None]).T @ q
                d = np.linalg.eigh(cov)[1][:, -1]
                new.append((c, d if float(d @ d0) >= 0 else -d))
            # the X's strings are perpendicular (its design): the nearest perpendicular pair, each line
            # turned by half their excess angle about their bisectors, so that a poor start cannot
            # let both lines settle on one string; the excess itself is kept for the pair tests
            p1, p2 = new[0][1], new[1][1]
            self._fit_excess_deg = abs(90.0 - math.degrees(math.acos(max(-1.0, min(1.0, float(p1 @ p2))))))
            u, v = p1 + p2, p1 - p2
            u, v = u / _norm(u), v / _norm(v)
            lines = [(new[0][0], (u + v) / math.sqrt(2.0)), (new[1][0], (u - v) / math.sqrt(2.0))]
        L = m.segment_length_mm
        (ca, dla), (cb, dlb) = lines
        s1, s2, _ = _closest_points(ca, dla, cb, dlb)
        ca, cb = ca + s1 * dla, cb + s2 * dlb  # centred on the crossing
        vals = sampler.segment_means(np.array([ca, cb]), np.array([dla, dlb]), L, 0.5)
        return Line(ca, dla, float(vals[0])), Line(cb, dlb, float(vals[1]))

    def _pair_geometry(self, a: Line, b: Line):
        """(t1, t2, gap) of two lines that could be the X (perpendicular, intersecting near both
        segments' centres), else None."""
        m = self.model
        cos_ab = abs(float(np.dot(a.direction, b.direction)))
        if math.degrees(math.asin(min(1.0, cos_ab))) > m.perpendicular_tol_deg:  # 90 deg - angle
            return None
        t1, t2, gap = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        half = 0.5 * m.string_length_mm + 2.0
        if gap > m.max_gap_mm or abs(t1) > half or abs(t2) > half:
            return None
        return t1, t2, gap

    def _pair_pose(self, sampler, a: Line, b: Line, t_s, status, geo: _Geometry | None = None) -> TargetPose | None:
        geometry = self._pair_geometry(a, b)
        if geometry is None:
            return None
        t1, t2, gap = geometry
        p = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        d1, d2 = self._oriented(a.direction, b.direction)
        n = _cross(d1, d2)
        n /= _norm(n)
        us_from_target = np.eye(4)
        y = _cross(n, d1)
        y /= _norm(y)
        us_from_target[:3, 0], us_from_target[:3, 1], us_from_target[:3, 2] = d1, y, n
        us_from_target[:3, 3] = p
        score = float(np.min(self._contrasts(sampler, a, b, geo)))
        return TargetPose(status, float(t_s), position_mm=p, normal=n, direction1=d1, direction2=d2,
                          us_from_target=us_from_target, score=score, gap_mm=gap)

    @staticmethod
    def _oriented(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signs chosen so d1 has a positive largest component and d1 x d2 points toward the probe (-z)."""
        d1 = d1 / _norm(d1)
        d2 = d2 / _norm(d2)
        if d1[int(np.argmax(np.abs(d1)))] < 0:
            d1 = -d1
        if _cross(d1, d2)[2] > 0:
            d2 = -d2
        return d1, d2


def _half_width(profile: np.ndarray, step_mm: float) -> float:
    """Half the width (mm) of the run around the peak of a sampled ``profile`` (``step_mm`` apart) that
    stands above half way between its peak and its lowest value (edges interpolated); 0 if flat."""
    p = np.asarray(profile, dtype=np.float64)
    k = int(np.argmax(p))
    lo = float(p.min())
    half = lo + 0.5 * (float(p[k]) - lo)
    if not p[k] > lo:
        return 0.0
    left = k
    while left > 0 and p[left - 1] >= half:
        left -= 1
    right = k
    while right < len(p) - 1 and p[right + 1] >= half:
        right += 1
    x0 = left - (p[left] - half) / (p[left] - p[left - 1]) if left > 0 else 0.0
    x1 = right + (p[right] - half) / (p[right] - p[right + 1]) if right < len(p) - 1 else float(len(p) - 1)
    return 0.5 * (x1 - x0) * step_mm


def _string_extent_python(ridge, inside, thr: float, c0: int, edge: int, step_mm: float, side: int = 0) -> float:
    """Length (mm) of the ridge through sample ``c0`` of a line, inf if it runs to the field's edge
    (reference for ``_sk.string_extent``; see :meth:`TargetTracker._extent_mm`).

    Parameters
    ----------
    ridge : (n,) array
        Ridge profile along the line, ``step_mm`` apart; the ridge is where it reaches ``thr``.
    inside : (n,) bool array
        Samples inside the field.
    edge : int
        A ridge ending within this many samples of the field's boundary runs to it.
    side : {0, -1, 1}
        0: both sides of ``c0`` (the kernel's); -1 / 1: the length on that side only.
    """
    n = len(ridge)
    length = 0.0
    for sign in ((-1, 1) if side == 0 else (side,)):
        i, dark, last = c0, 0, c0
        while 0 <= i < n and inside[i]:
            if ridge[i] >= thr:
                last, dark = i, 0
            elif abs(i - c0) > 3:  # the 1.5 mm under a crossing string never ends the ridge
                dark += 1
                if dark > 6:
                    break
            i += sign
        # bright up to (nearly) the boundary: the line leaves the field while still a ridge
        j = last + sign * edge
        if j < 0 or j >= n or not inside[j]:
            return math.inf
        length += abs(last - c0) * step_mm
    return length
