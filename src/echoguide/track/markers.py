"""Passive-marker detection (thesis section 3.2.3) with model-checked assignment.

A slice through the found axis, oriented with the shaft horizontal (rows:
height above the leading surface toward the probe, columns: distance along
the shaft), is matched against a marker template by NCC (Eq. 3.12). Peaks
are candidate markers; a triple (ring 1, ring 2, helix) is accepted only if
its spacings fit the :class:`~echoguide.markers.MarkerLayout` (ring spacing
within a tolerance, helix within its one-turn range), its tip agrees with the
shaft's visible extent and, when tracking, with the previous frame. The tip
is then 3 mm (``tip_offset_mm``) before ring 1 and the roll follows from the
ratio x2 / x1 (helix - ring 2 over ring 2 - ring 1), which is linear in the
roll angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.markers import MarkerLayout

__all__ = ["MarkerFit", "marker_template", "match_profile", "find_peaks", "assign_markers"]


@dataclass(frozen=True)
class MarkerFit:
    """An accepted marker triple, as offsets (mm) along the shaft from the slice origin."""

    offsets_mm: np.ndarray  # (3,) ring 1, ring 2, helix
    scores: np.ndarray  # (3,) NCC of each
    tip_offset_mm: float
    roll_rad: float


def marker_template(layout: MarkerLayout, pixel_mm: float, heights_mm: np.ndarray, *,
                    blur_along_mm: float = 0.0, blur_height_mm: float = 0.35) -> np.ndarray:
    """Template (len(heights), n_s): the surface line, raised and brightened over one marker band.

    ``blur_along_mm``, ``blur_height_mm``: the PSF's sigmas along the shaft and toward the probe
    (the band is seen through them); the template spans the band and twice the blur on each side.
    """
    half = max(layout.band_width_mm, 0.5 * layout.band_width_mm + 2.0 * blur_along_mm)
    s = np.arange(-2 * half, 2 * half + 1e-9, pixel_mm) if blur_along_mm == 0 else \
        np.arange(-half, half + 1e-9, pixel_mm)
    bump = np.clip(1.0 - (s / (0.5 * layout.band_width_mm)) ** 2, 0.0, None)
    surface = layout.height_mm * bump  # height of the echo above the plain shaft surface
    img = np.exp(-0.5 * ((heights_mm[:, None] - surface[None, :]) / blur_height_mm) ** 2) * (0.5 + bump[None, :])
    if blur_along_mm > 0:
        k = np.arange(-3 * blur_along_mm, 3 * blur_along_mm + 1e-9, pixel_mm)
        g = np.exp(-0.5 * (k / blur_along_mm) ** 2)
        img = np.stack([np.convolve(row, g / g.sum(), mode="same") for row in img])
    return img


def match_profile(slice_img: np.ndarray, template: np.ndarray) -> np.ndarray:
    """NCC of the template at every column offset of the slice; out (n_cols - template_cols + 1,)."""
    h, w = template.shape
    if slice_img.shape[0] != h or slice_img.shape[1] < w:
        raise ValueError("slice and template heights differ, or slice narrower than template")
    win = np.lib.stride_tricks.sliding_window_view(slice_img, (h, w))[0]  # (n, h, w)
    p = win.reshape(win.shape[0], -1).astype(np.float64)
    p = p - p.mean(axis=1, keepdims=True)
    q = (template - template.mean()).ravel()
    den = np.sqrt((p * p).sum(axis=1) * (q @ q))
    out = np.zeros(len(p))
    ok = den > 0
    out[ok] = (p[ok] @ q) / den[ok]
    return out


def find_peaks(score: np.ndarray, pixel_mm: float, *, min_score: float, min_separation_mm: float) -> list[int]:
    """Indices of local maxima above ``min_score``, greedily separated by ``min_separation_mm``."""
    sep = max(1, int(round(min_separation_mm / pixel_mm)))
    order = np.argsort(-score)
    taken: list[int] = []
    for i in order:
        if score[i] < min_score:
            break
        if all(abs(i - t) >= sep for t in taken):
            taken.append(int(i))
    return sorted(taken)


def assign_markers(peaks_mm: np.ndarray, scores: np.ndarray, layout: MarkerLayout, *, extent_tip_mm: float,
                   tol_mm: float = 1.2, extent_tol_mm: float = 3.0, extent_before_mm: float = 3.0,
                   prev_tip_mm: float | None = None,
                   prev_tol_mm: float = 4.0, roll_from: str = "distance",
                   prev_roll_rad: float | None = None, roll_tol_rad: float = math.radians(20.0),
                   pair_extent_tol_mm: float = 3.0, pair_prev_tol_mm: float = 4.0,
                   pairs: bool = True) -> MarkerFit | None:
    """The best triple consistent with the layout (and the visible extent / previous tip), or None.

    ``peaks_mm`` are candidate offsets along the shaft (increasing away from
    the tip); ``extent_tip_mm`` is where the shaft's visible echo starts. The
    markers' tip may lie up to ``extent_before_mm`` before it (toward the tip:
    the echo near the tip can be masked, e.g. by a leaflet beside the shaft)
    and ``extent_tol_mm`` after it.
    ``roll_from``: ``"ratio"`` decodes the helix position as the thesis does,
    from x2 / x1 (insensitive to a speed-of-sound scale error, but the short
    ring gap x1 amplifies localisation noise: 0.1 mm on x1 is ~7 degrees);
    ``"distance"`` uses x2 in millimetres (for a calibrated probe, about half
    the roll noise).
    ``prev_roll_rad``: the roll of the previous frame's fit, when tracking. A triple must
    then give a roll within ``roll_tol_rad`` of it (a shaft does not spin between two
    volumes; a triple that does has taken a tissue echo for a marker). With it, a
    *pair* of markers is accepted when no triple is (tissue beside the shaft can hide one
    marker): ring 1 and ring 2 (roll kept), or either ring and the helix where the
    previous roll puts it (roll from the pair), within ``tol_mm``. A pair is weaker
    evidence (the helix and the echo of its end a few mm on mimic ring 2 and the helix),
    so its tip must agree with the extent within ``pair_extent_tol_mm`` and with the
    previous tip within ``pair_prev_tol_mm`` (or the triple's tolerances where tighter),
    and a pair that fits two hypotheses with different tips is ambiguous and rejected
    (``pairs=False``: triples only).
    """
    if roll_from not in ("distance", "ratio"):
        raise ValueError(f"roll_from must be 'distance' or 'ratio', got {roll_from!r}")
    r1, r2 = layout.ring_offsets_mm
    ring_gap = r2 - r1
    lo = layout.helix_start_mm - r2 - tol_mm
    hi = layout.helix_start_mm + layout.helix_pitch_mm - r2 + tol_mm
    best: MarkerFit | None = None
    best_score = -math.inf
    n = len(peaks_mm)
    for a in range(n):
        tip = peaks_mm[a] - layout.tip_offset_mm
        if not (-extent_before_mm <= tip - extent_tip_mm <= extent_tol_mm):
            continue
        if prev_tip_mm is not None and abs(tip - prev_tip_mm) > prev_tol_mm:
            continue
        for b in range(a + 1, n):
            x1 = peaks_mm[b] - peaks_mm[a]
            if abs(x1 - ring_gap) > tol_mm:
                continue
            for c in range(b + 1, n):
                x2 = peaks_mm[c] - peaks_mm[b]
                if not lo <= x2 <= hi:
                    continue
                total = scores[a] + scores[b] + scores[c]
                if total > best_score:
                    # the thesis' ratio: helix offset from ring 2 in units of the ring gap
                    helix_from_tip = r2 + ((x2 / x1) * ring_gap if roll_from == "ratio" else x2)
                    roll = layout.roll_from_helix_offset(float(np.clip(
                        helix_from_tip, layout.helix_start_mm, layout.helix_start_mm + layout.helix_pitch_mm)))
                    if prev_roll_rad is not None and _angle_diff(roll, prev_roll_rad) > roll_tol_rad:
                        continue
                    best_score = total
                    best = MarkerFit(np.array([peaks_mm[a], peaks_mm[b], peaks_mm[c]]),
                                     np.array([scores[a], scores[b], scores[c]]), float(tip), roll)
    if best is not None or prev_roll_rad is None or not pairs:
        return best
    return _assign_pair(peaks_mm, scores, layout, extent_tip_mm=extent_tip_mm, tol_mm=tol_mm,
                        extent_tol_mm=min(extent_tol_mm, pair_extent_tol_mm), extent_before_mm=extent_before_mm,
                        prev_tip_mm=prev_tip_mm, prev_tol_mm=min(prev_tol_mm, pair_prev_tol_mm),
                        prev_roll_rad=prev_roll_rad)


def _angle_diff(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi]."""
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _assign_pair(peaks_mm, scores, layout: MarkerLayout, *, extent_tip_mm, tol_mm, extent_tol_mm, extent_before_mm,
                 prev_tip_mm, prev_tol_mm, prev_roll_rad) -> MarkerFit | None:
    """Two of the three markers, the helix where ``prev_roll_rad`` puts it (see :func:`assign_markers`)."""
    r1, r2 = layout.ring_offsets_mm
    h = layout.helix_visible_offset_mm(prev_roll_rad)
    # (first marker's offset from the tip, spacing to the second, which markers)
    hypotheses = ((r1, r2 - r1, "rings"), (r1, h - r1, "ring1+helix"), (r2, h - r2, "ring2+helix"))
    fits = []
    n = len(peaks_mm)
    for a in range(n):
        for b in range(a + 1, n):
            x = peaks_mm[b] - peaks_mm[a]
            for first, spacing, kind in hypotheses:
                if abs(x - spacing) > tol_mm:
                    continue
                tip = peaks_mm[a] - first
                if not (-extent_before_mm <= tip - extent_tip_mm <= extent_tol_mm):
                    continue
                if prev_tip_mm is not None and abs(tip - prev_tip_mm) > prev_tol_mm:
                    continue
                if kind == "rings":
                    roll, offs = float(prev_roll_rad) % (2 * math.pi), (r1, r2, h)
                else:
                    helix = float(np.clip(x + first, layout.helix_start_mm, layout.helix_start_mm + layout.helix_pitch_mm))
                    roll, offs = layout.roll_from_helix_offset(helix), (r1, r2, helix)
                fits.append((scores[a] + scores[b], MarkerFit(tip + np.array(offs, dtype=float),
                                                              np.array([scores[a], scores[b], 0.0]), float(tip), roll)))
    if not fits:
        return None
    fits.sort(key=lambda f: -f[0])
    best = fits[0][1]
    if any(abs(f.tip_offset_mm - best.tip_offset_mm) > tol_mm for _, f in fits[1:]):
        return None  # the peaks fit two marker hypotheses with different tips: ambiguous
    return best
