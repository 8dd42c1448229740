"""X-fiducial target tracking (thesis section 4.1.2): two crossed strings found with the Radon machinery.

Detection finds thin-line candidates (short Radon segments ranked by ridge
contrast, refined to sub-voxel / sub-degree), drops every candidate that
could be the instrument (along the excluded :class:`InstrumentPose`'s
shaft, or shaft-like: a long ridge that enters the field from its
boundary), and keeps the best pair of lines that intersect (closest
approach under ``max_gap_mm``) and are perpendicular (within
``perpendicular_tol_deg``), near both segments' centres. The target is the
midpoint of the two lines' closest approach; its normal is d1 x d2.

Tracking moves the whole X by the translation (searched on a grid around
the position predicted from the last two poses) that maximises the summed
Radon value of both strings, then refines each string locally; the pair
must still pass the same tests, else the tracker re-detects.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass

import numpy as np

from echoguide.track.instrument import InstrumentPose
from echoguide.track.radon import BACKENDS, RadonSampler, check_tracking_volume
from echoguide.track.search import (Line, coarse_candidates, fit_ridge_line, perturbation_basis, refine_line,
                                    ridge_contrast)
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
    min_contrast : minimum ridge contrast (grey levels) of each string.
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
    memory_s, max_reacquire_mm : for ``memory_s`` after a loss, a re-detected target must
        lie within ``max_reacquire_mm`` of where it was last seen.
    search_radius_mm, search_step_mm : translation window of ``update`` around the
        predicted position (the cam moves the target up to ~5 mm between volumes).
    """

    string_length_mm: float = 14.0
    segment_length_mm: float = 10.0
    max_gap_mm: float = 1.5
    perpendicular_tol_deg: float = 15.0
    min_contrast: float = 20.0
    instrument_clearance_mm: float = 3.0
    instrument_angle_deg: float = 15.0
    max_string_extent_mm: float = 30.0
    search_radius_mm: float = 4.5
    search_step_mm: float = 1.5
    tip_margin_mm: float = 1.5
    shadow_half_width_mm: float = 1.5
    memory_s: float = 1.0
    max_reacquire_mm: float = 12.0

    def __post_init__(self) -> None:
        for name in ("string_length_mm", "segment_length_mm", "max_gap_mm", "search_radius_mm", "search_step_mm"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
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


def _closest_points(c1, d1, c2, d2):
    """Parameters (t1, t2) of the closest points of two lines c + t d, and their distance."""
    w = c1 - c2
    b = float(np.dot(d1, d2))
    den = 1.0 - b * b
    if den < 1e-9:
        return 0.0, float(np.dot(w, d2)), float(np.linalg.norm(w - np.dot(w, d2) * d2))
    dd, e = float(np.dot(d1, w)), float(np.dot(d2, w))
    t1 = (b * e - dd) / den
    t2 = (e - b * dd) / den
    gap = float(np.linalg.norm((c1 + t1 * d1) - (c2 + t2 * d2)))
    return t1, t2, gap


class TargetTracker:
    """Track the X fiducial from volume to volume.

    Parameters
    ----------
    model : TargetModel
    backend : {"numba", "numpy"}
    """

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

    def reset(self) -> None:
        self._last = None
        self._lines = None
        self._history = []
        self._ever_found = False
        self.reinit_count = 0

    # ------------------------------------------------------------------ public
    def detect(self, volume: Volume, *, exclude: InstrumentPose | None = None) -> TargetPose:
        """Search the whole volume; ``exclude`` is the instrument's current pose."""
        sampler = self._prepare(volume, exclude)
        pose = self._detect(sampler, volume.timestamp_s, exclude, "tracking")
        self._remember(pose)
        return pose

    def update(self, volume: Volume, *, exclude: InstrumentPose | None = None) -> TargetPose:
        """Search around the predicted position; detect again (``"reinitialized"``) when lost."""
        sampler = self._prepare(volume, exclude)
        if self._lines is not None:
            pose = self._track(sampler, volume.timestamp_s, exclude)
            if pose.found:
                self._remember(pose)
                return pose
        first = not self._ever_found
        near = None
        if self._last is not None and abs(volume.timestamp_s - self._last.timestamp_s) <= self.model.memory_s:
            near = self._last.position_mm  # the target cannot have jumped far since it was lost
        pose = self._detect(sampler, volume.timestamp_s, exclude, "tracking" if first else "reinitialized",
                            near=near)
        if pose.found and not first:
            self.reinit_count += 1
        self._remember(pose)
        return pose

    # ----------------------------------------------------------------- stages
    def _prepare(self, volume, exclude) -> RadonSampler:
        check_tracking_volume(volume)
        if exclude is not None and not isinstance(exclude, InstrumentPose):
            raise TypeError(f"exclude must be an InstrumentPose or None, got {type(exclude).__name__}")
        return RadonSampler(volume, backend=self.backend)

    def _remember(self, pose: TargetPose) -> None:
        if pose.found:
            self._last = pose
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
            dist = float(np.linalg.norm(v - s * exclude.direction))
            if ang < m.instrument_angle_deg and dist < m.instrument_clearance_mm + 2.0 and s > -m.string_length_mm:
                return True  # along the shaft
            if s > m.tip_margin_mm and dist < m.instrument_clearance_mm:
                return True  # on the shaft's body: its markers and rim make short ridges in any direction
            if detecting and float(np.linalg.norm(v)) < m.instrument_clearance_mm + 1.0:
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
        q = sampler.sample(pts)
        e1, e2 = perturbation_basis(line.direction)
        side = np.max([sampler.sample(pts + 2.5 * e[None]) for e in (e1, -e1, e2, -e2)], axis=0)
        ridge = np.convolve(q - side, np.ones(5) / 5, mode="same")  # 2.5 mm box: noise must not bridge gaps
        c0 = len(s) // 2
        level = float(np.median(ridge[c0 - 6: c0 + 7]))
        if level <= 0:
            return 0.0
        thr = 0.5 * level
        edge_mm = 2.0
        length = 0.0
        for sign in (-1, 1):
            i, dark, last = c0, 0, c0
            while 0 <= i < len(s) and inside[i]:
                if ridge[i] >= thr:
                    last, dark = i, 0
                else:
                    dark += 1
                    if dark > 6:
                        break
                i += sign
            # bright up to (nearly) the boundary: the line leaves the field while still a ridge
            j = last + sign * int(round(edge_mm / step))
            if j < 0 or j >= len(s) or not inside[j]:
                return math.inf
            length += abs(last - c0) * step
        return length

    def _detect(self, sampler, t_s, exclude, status, near=None) -> TargetPose:
        m = self.model
        L = m.segment_length_mm
        cands = coarse_candidates(sampler, L, max_keep=12, ridge_offset_mm=2.0)
        lines = []
        for c in cands:
            r = refine_line(sampler, c, L, self._levels)
            if self._contrast(sampler, r) < m.min_contrast or self._is_instrument(sampler, r, exclude, True):
                continue
            lines.append(r)
        best = None
        for a, b in itertools.combinations(lines, 2):
            if self._pair_pose(sampler, a, b, t_s, status) is None:
                continue
            a2, b2 = self._polish(sampler, a, b, exclude)
            pose = self._pair_pose(sampler, a2, b2, t_s, status)
            if pose is not None and near is not None and \
                    float(np.linalg.norm(pose.position_mm - near)) > self.model.max_reacquire_mm:
                continue
            if pose is not None and (best is None or pose.score > best[0].score):
                best = (pose, (a2, b2))
        if best is None:
            return TargetPose("lost", float(t_s))
        # Polish the winning pair once more as tracking would (fine local search, crossing-centred refit).
        a, b = (refine_line(sampler, x, L, self._track_levels) for x in best[1])
        a, b = self._polish(sampler, a, b, exclude)
        pose = self._pair_pose(sampler, a, b, t_s, status)
        if pose is None:
            pose, (a, b) = best
        self._lines = (a, b)
        return pose

    def _track(self, sampler, t_s, exclude) -> TargetPose:
        m = self.model
        L = m.segment_length_mm
        a, b = self._lines
        centre = self._history[-1][1]
        predicted = centre
        if len(self._history) == 2:
            (t0, p0), (t1, p1) = self._history
            if t1 > t0:
                predicted = p1 + (p1 - p0) * (t_s - t1) / (t1 - t0)
        # Translate the whole X on a grid around the prediction: both strings move together.
        r = np.arange(-m.search_radius_mm, m.search_radius_mm + 1e-9, m.search_step_mm)
        shifts = np.array(list(itertools.product(r, r, r))) + (predicted - centre)[None]
        coarse = sampler.coarse()
        va = coarse.segment_means(a.center_mm[None] + shifts, np.broadcast_to(a.direction, shifts.shape), L, 1.0)
        vb = coarse.segment_means(b.center_mm[None] + shifts, np.broadcast_to(b.direction, shifts.shape), L, 1.0)
        best = shifts[int(np.argmax(va + vb))]
        ra = refine_line(sampler, Line(a.center_mm + best, a.direction, -math.inf), L, self._track_levels)
        rb = refine_line(sampler, Line(b.center_mm + best, b.direction, -math.inf), L, self._track_levels)
        for line in (ra, rb):
            if self._contrast(sampler, line) < m.min_contrast or self._is_instrument(sampler, line, exclude):
                return TargetPose("lost", float(t_s))
        if self._pair_pose(sampler, ra, rb, t_s, "tracking") is None:
            return TargetPose("lost", float(t_s))
        ra, rb = self._polish(sampler, ra, rb, exclude)
        pose = self._pair_pose(sampler, ra, rb, t_s, "tracking")
        if pose is None:
            return TargetPose("lost", float(t_s))
        self._lines = (ra, rb)
        return pose

    def _contrast(self, sampler, line: Line) -> float:
        return float(ridge_contrast(sampler, line.center_mm[None], line.direction[None], np.array([line.value]),
                                    self.model.segment_length_mm, offset_mm=2.0, step_mm=0.5)[0])

    def _unshadowed(self, exclude: InstrumentPose | None):
        """Mask function: True for points not under the excluded shaft (beams along +z of the us frame).

        A string's cross-sections in the shaft's acoustic shadow, or within a
        PSF width of its edge, are dimmed on one side, which would skew their
        ridge centres; the fit leaves them out.
        """
        if exclude is None or not exclude.found:
            return None
        tip, d = exclude.tip_mm, exclude.direction
        reach = self.model.shadow_half_width_mm

        def keep(points: np.ndarray) -> np.ndarray:
            # closest approach between the vertical beam through each point and the shaft axis
            dz = np.array([0.0, 0.0, 1.0])
            w = points - tip[None]
            b = float(d @ dz)
            den = max(1.0 - b * b, 1e-9)
            wd, wz = w @ d, w @ dz
            t_beam = (b * wd - wz) / den  # along the beam from the point (negative: above it)
            s_axis = (wd - b * wz) / den
            gap = np.linalg.norm(w + t_beam[:, None] * dz[None] - s_axis[:, None] * d[None], axis=1)
            shadowed = (gap < reach) & (s_axis > 0.0) & (t_beam < 0.0)
            return ~shadowed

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

    def _pair_pose(self, sampler, a: Line, b: Line, t_s, status) -> TargetPose | None:
        m = self.model
        cos_ab = abs(float(np.dot(a.direction, b.direction)))
        if math.degrees(math.asin(min(1.0, cos_ab))) > m.perpendicular_tol_deg:  # 90 deg - angle
            return None
        t1, t2, gap = _closest_points(a.center_mm, a.direction, b.center_mm, b.direction)
        half = 0.5 * m.string_length_mm + 2.0
        if gap > m.max_gap_mm or abs(t1) > half or abs(t2) > half:
            return None
        p = 0.5 * ((a.center_mm + t1 * a.direction) + (b.center_mm + t2 * b.direction))
        d1, d2 = self._oriented(a.direction, b.direction)
        n = np.cross(d1, d2)
        n /= np.linalg.norm(n)
        us_from_target = np.eye(4)
        y = np.cross(n, d1)
        y /= np.linalg.norm(y)
        us_from_target[:3, 0], us_from_target[:3, 1], us_from_target[:3, 2] = d1, y, n
        us_from_target[:3, 3] = p
        score = min(self._contrast(sampler, a), self._contrast(sampler, b))
        return TargetPose(status, float(t_s), position_mm=p, normal=n, direction1=d1, direction2=d2,
                          us_from_target=us_from_target, score=score, gap_mm=gap)

    @staticmethod
    def _oriented(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signs chosen so d1 has a positive largest component and d1 x d2 points toward the probe (-z)."""
        d1 = d1 / np.linalg.norm(d1)
        d2 = d2 / np.linalg.norm(d2)
        if d1[int(np.argmax(np.abs(d1)))] < 0:
            d1 = -d1
        if np.cross(d1, d2)[2] > 0:
            d2 = -d2
        return d1, d2

