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
"""

from __future__ import annotations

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
from echoguide.track.radon import _SERIAL_BELOW, BACKENDS, RadonSampler, check_tracking_volume, sample_numpy
from echoguide.track.search import (Line, _cross, _norm, _parabolic_offset, coarse_candidates, fit_ridge_line,
                                    perturbation_bases, perturbation_basis, refine_line, ridge_contrast)
from echoguide.volume import Volume

logger = logging.getLogger(__name__)

__all__ = ["TargetModel", "TargetPose", "TargetTracker"]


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
        least this long (mm); tracking does not ask for it.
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
    min_string_extent_mm: float = 8.0
    min_x_score: float = 20.0
    track_min_contrast: float = 12.0
    track_min_x_score: float = 10.0
    track_relative: float = 0.4
    contrast_offset_mm: float = 2.0
    contrast_offset_across_mm: float = 3.0

    def __post_init__(self) -> None:
        for name in ("string_length_mm", "segment_length_mm", "max_gap_mm", "search_radius_mm", "search_step_mm",
                     "side_offset_mm", "normal_offset_mm", "partner_step_deg", "roi_radius_mm", "max_reacquire_mm",
                     "contrast_offset_mm", "contrast_offset_across_mm"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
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

    def reset(self) -> None:
        self._last = None
        self._last_lines = None
        self._scores = []
        self._lines = None
        self._history = []
        self._ever_found = False
        self.reinit_count = 0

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

    def _is_instrument(self, sampler, line: Line, exclude: InstrumentPose | None, detecting: bool = False) -> bool:
        m = self.model
        if exclude is not None and exclude.found:
            ang = math.degrees(math.acos(min(1.0, abs(float(np.dot(line.direction, exclude.direction))))))
            v = line.center_mm - exclude.tip_mm
            s = float(np.dot(v, exclude.direction))
            dist = _norm(v - s * exclude.direction)
            if ang < m.instrument_angle_deg and dist < m.instrument_clearance_mm + 2.0 and s > -m.string_length_mm:
                return True  # along the shaft
            if s > m.tip_margin_mm and dist < m.instrument_clearance_mm:
                return True  # on the shaft's body: its markers and rim make short ridges in any direction
            if detecting and _norm(v) < m.instrument_clearance_mm + 1.0:
                return True  # centred on the tip's echo (its end cap); a string touched by the tip is
                # still found through candidates centred elsewhere along it
        # shaft-like: a long ridge, or one that runs to the field's boundary
        return self._extent_mm(sampler, line) > m.max_string_extent_mm

    def _extent_mm(self, sampler, line: Line) -> float:
        """Length of the ridge along the line through the segment (mm); inf if it runs to the field's edge."""
        step = 0.5
        s = np.arange(-60.0, 60.0 + step, step)
        pts = line.center_mm[None] + s[:, None] * line.direction[None]
        nz, ny, nx = sampler.voxels.shape
        ijk = sampler.to_ijk(pts)
        inside = np.all((ijk >= 0) & (ijk <= np.array([nx - 1, ny - 1, nz - 1])), axis=1)
        e1, e2 = perturbation_basis(line.direction)
        o1, o2 = self.model.contrast_offset_mm + 0.5, self.model.contrast_offset_across_mm + 0.5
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
        run = _sk.string_extent if sampler.backend == "numba" else _string_extent_python
        return run(ridge, inside, 0.5 * level, c0, int(round(2.0 / step)), step)

    def _detect(self, sampler, t_s, exclude, status, center=None, radius=None) -> TargetPose:
        m = self.model
        L = m.segment_length_mm
        if center is not None:
            # pool only what the candidates, their partners and the refinement can reach
            reach = radius + 1.5 * m.string_length_mm + 6.0
            sampler.restrict_coarse(center - reach, center + reach)
            cands = coarse_candidates(sampler, L, max_keep=m.detect_candidates, ridge_offset_mm=2.0,
                                      ridge_offset_across_mm=self._coarse_across_mm(),
                                      center_mm=center, radius_mm=radius + 0.5 * m.string_length_mm)
        else:
            cands = coarse_candidates(sampler, L, max_keep=m.detect_candidates, ridge_offset_mm=2.0,
                                      ridge_offset_across_mm=self._coarse_across_mm())
        contrast: dict[int, float] = {}
        instrument: dict[int, bool] = {}

        def is_instrument(line: Line) -> bool:  # checked once per line, and only when needed
            if id(line) not in instrument:
                instrument[id(line)] = self._is_instrument(sampler, line, exclude, True)
            return instrument[id(line)]

        lines = []
        for c in cands:
            r = refine_line(sampler, c, L, self._levels)
            contrast[id(r)] = self._contrast(sampler, r)
            if contrast[id(r)] >= m.min_contrast:
                lines.append(r)
        pairs = [(a, b) for a, b in itertools.combinations(lines, 2) if self._pair_geometry(a, b) is not None]
        for r in lines[:self._partner_lines]:  # one string among the candidates is enough: look for its partner
            if is_instrument(r):
                continue
            for p in self._partners(sampler, r):
                contrast[id(p)] = self._contrast(sampler, p)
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
            a2, b2 = self._polish(sampler, a, b, exclude)
            pose = self._pair_pose(sampler, a2, b2, t_s, status)
            if pose is None or pose.score < m.min_contrast:
                continue
            if center is not None and float(np.linalg.norm(pose.position_mm - center)) > radius:
                continue
            if not (self._detectable(sampler, a2, exclude) and self._detectable(sampler, b2, exclude)):
                continue
            x_score = self._x_score(sampler, pose)
            if x_score < m.min_x_score:
                continue
            passed += 1
            if best is None or pose.score > best[0].score:
                best = (pose, (a2, b2), x_score)
        if best is None:
            return TargetPose("lost", float(t_s))
        # Polish the winning pair once more as tracking would (fine local search, crossing-centred refit).
        a, b = (refine_line(sampler, x, L, self._track_levels) for x in best[1])
        a, b = self._polish(sampler, a, b, exclude)
        pose = self._pair_pose(sampler, a, b, t_s, status)
        x_score = None if pose is None else self._x_score(sampler, pose)
        if pose is None or pose.score < m.min_contrast or not (
                self._detectable(sampler, a, exclude) and self._detectable(sampler, b, exclude)) or \
                x_score < m.min_x_score:
            pose, (a, b), x_score = best
        self._lines = (a, b)
        self._x_last = x_score
        return pose

    def _x_score(self, sampler, pose: TargetPose) -> float:
        """The tracking score (see :meth:`_lattice_search`) of the X at ``pose``, best within 1.5 mm.

        Tissue edges that happen to cross (on the atrial wall, say) lie on a surface, which
        lights the side lines off the X's plane: their score is near zero, a string X's is not.
        Sampled on a sampler of its own, whose pooled region it may restrict.
        """
        own = RadonSampler(sampler.volume, backend=sampler.backend, _voxels=sampler.voxels,
                           _ijk_from_us=sampler.ijk_from_us)
        return self._lattice_search(own, pose.position_mm, pose.direction1, pose.direction2, radius_mm=1.5)[1]

    def _detectable(self, sampler, line: Line, exclude) -> bool:
        """A detected, crossing-centred string: not the instrument, and a ridge at least
        ``min_string_extent_mm`` long.

        (A marker band across the shaft is a short, bright ridge; with the instrument lost
        it and the shaft would otherwise make an X.) The tip may touch the crossing: the
        tip-echo test of the candidates does not apply here.
        """
        if self._is_instrument(sampler, line, exclude):
            return False
        return self._extent_mm(sampler, line) >= self.model.min_string_extent_mm

    def _partners(self, sampler, line: Line, n_keep: int = 1) -> list[Line]:
        """The best lines perpendicular to ``line`` that cross it near its centre (refined).

        Every direction perpendicular to the axis (``partner_step_deg`` apart) at crossings
        every 1.5 mm within half a string length of the centre, ranked by ridge contrast
        on the pooled volume; the ``n_keep`` best distinct ones are refined.
        """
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
        ridge = ridge_contrast(coarse, cents, ds, vals, L, offset_mm=2.0, step_mm=1.5,
                               offset_across_mm=self._coarse_across_mm())
        out: list[Line] = []
        for i in np.argsort(-ridge):
            if len(out) >= n_keep or ridge[i] < 0.5 * m.min_contrast:
                break
            cand = Line(cents[i], ds[i], float(vals[i]))
            if any(abs(float(np.dot(cand.direction, o.direction))) > math.cos(math.radians(20.0)) for o in out):
                continue
            out.append(refine_line(sampler, cand, L, self._levels))
        return out

    def _coarse_across_mm(self) -> float:
        """Across offset of the side lines on the pooled volume (its ridges are ~1 mm wider)."""
        return self.model.contrast_offset_across_mm + 1.0

    def _predicted(self, t_s: float) -> np.ndarray:
        p1 = self._history[-1][1]
        if len(self._history) == 2:
            (t0, p0), (t1, _) = self._history
            if t1 > t0:
                return p1 + self.model.prediction_gain * (p1 - p0) * (t_s - t1) / (t1 - t0)
        return p1

    def _lattice_search(self, sampler, centre: np.ndarray, d1: np.ndarray, d2: np.ndarray,
                        radius_mm: float | None = None) -> tuple[np.ndarray, float]:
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
        maximum is refined by a parabola on each lattice axis.
        """
        m = self.model
        h = m.search_step_mm
        hn = 0.5 * h
        n = _cross(d1, d2)
        n /= _norm(n)
        radius = m.search_radius_mm if radius_mm is None else radius_mm
        R = max(1, round(radius / h))
        Rn = max(1, round(radius / hn))
        w = max(2, round((0.5 * m.string_length_mm - 1.0) / h))  # arm reach, lattice steps
        q = max(1, round(m.side_offset_mm / h))
        qn = max(1, round(m.normal_offset_mm / hn))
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
        g2 = max(g, round(0.5 * m.side_offset_mm / h))  # in-plane side lines skip the other string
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
        crossing was at ``last``, around ``predicted`` (default: from the last two poses)."""
        m = self.model
        L = m.segment_length_mm
        a, b = self._lines if lines is None else lines
        last = self._history[-1][1] if last is None else last
        predicted = self._predicted(t_s) if predicted is None else predicted
        # Translate the whole X on a lattice around the prediction: both strings move together.
        shift, score = self._lattice_search(sampler, predicted, a.direction, b.direction)
        min_x, min_c = m.track_min_x_score, m.track_min_contrast
        if self._scores:  # the X scores about the same from one volume to the next: a collapse is a loss
            min_x = max(min_x, m.track_relative * float(np.median([x for x, _ in self._scores])))
            min_c = max(min_c, m.track_relative * float(np.median([c for _, c in self._scores])))
        if score < min_x:
            return TargetPose("lost", float(t_s))
        offset = predicted + shift - last
        ra = refine_line(sampler, Line(a.center_mm + offset, a.direction, -math.inf), L, self._track_levels)
        rb = refine_line(sampler, Line(b.center_mm + offset, b.direction, -math.inf), L, self._track_levels)
        if float(np.min(self._contrasts(sampler, ra, rb))) < min_c or self._pair_geometry(ra, rb) is None:
            return TargetPose("lost", float(t_s))
        if self._is_instrument(sampler, ra, exclude) or self._is_instrument(sampler, rb, exclude):
            return TargetPose("lost", float(t_s))
        ra, rb = self._polish(sampler, ra, rb, exclude)
        pose = self._pair_pose(sampler, ra, rb, t_s, status)
        if pose is None or pose.score < min_c:
            return TargetPose("lost", float(t_s))
        self._lines = (ra, rb)
        self._x_last = score
        return pose

    def _ridge(self, sampler, centers, directions, values, length_mm: float, step_mm: float = 0.5) -> np.ndarray:
        """Segment values minus the brightest of four parallel segments beside them, (N,).

        As :func:`~echoguide.track.search.ridge_contrast`, but the side segments lie
        ``contrast_offset_mm`` toward / away from the probe and ``contrast_offset_across_mm``
        across: a thin string is sharp along the beam (the pulse length) but as wide as the
        lateral / elevation beam across it, and log compression widens its grey-level profile
        further, so at 2 mm across the string's own echo is still ~3/4 of its peak grey level.
        """
        m = self.model
        e1, e2 = perturbation_bases(directions)
        o1, o2 = m.contrast_offset_mm, m.contrast_offset_across_mm
        offs = np.concatenate([centers + o1 * e1, centers - o1 * e1, centers + o2 * e2, centers - o2 * e2])
        side = sampler.segment_means(offs, np.tile(directions, (4, 1)), length_mm, step_mm).reshape(4, len(centers))
        return values - side.max(axis=0)

    def _contrasts(self, sampler, *lines: Line) -> np.ndarray:
        """:meth:`_contrast` of several lines in one evaluation, (N,)."""
        return self._ridge(sampler, np.array([x.center_mm for x in lines]), np.array([x.direction for x in lines]),
                           np.array([x.value for x in lines]), self.model.segment_length_mm)

    def _contrast(self, sampler, line: Line) -> float:
        return float(self._ridge(sampler, line.center_mm[None], line.direction[None], np.array([line.value]),
                                 self.model.segment_length_mm)[0])

    def _unshadowed(self, exclude: InstrumentPose | None):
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
        reach = self.model.shadow_half_width_mm
        clearance = self.model.instrument_clearance_mm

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

    def _pair_pose(self, sampler, a: Line, b: Line, t_s, status) -> TargetPose | None:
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
        score = float(np.min(self._contrasts(sampler, a, b)))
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


def _string_extent_python(ridge, inside, thr: float, c0: int, edge: int, step_mm: float) -> float:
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
    """
    n = len(ridge)
    length = 0.0
    for sign in (-1, 1):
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
