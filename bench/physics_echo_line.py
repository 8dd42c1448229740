"""How straight along the true axis is a shaft's echo in the physics set? Prints one JSON object.

A diagnostic of the data, not of a tracker: on every instrument volume of a
labelled folder (default: the committed physics validation set), the
amplitude-weighted centroid of the echo is taken on cross-sections every
0.5 mm along the shaft, inside a cylinder of radius ``r + margin`` about the
current axis, and a line is fitted through those centroids; the cylinder is
then moved onto that line (lowered by the first pass's mean centroid height,
the lit rim lying above the axis) and the fit repeated. The iteration *starts
on the true axis*, so what it converges to is where the echo itself lies:
its angle to the true axis is a floor for every estimator that follows the
echo's centroid (ridge centres, ribbon fits, RANSAC on bright voxels), and
the first pass (``truth_centred``), whose window still sits on the truth, is
an optimistic bound. The instrument tracker's own errors (its default
settings, whole-volume detection) on the same volumes are reported beside.

Grey levels are mapped to amplitude with a nominal 50 dB display range (the
weights only need to be monotone and to favour the echo's core).

Usage::

    python bench/physics_echo_line.py [--folder DIR] [--margins 1.5 3 5] [--iterations 6]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates

ROOT = Path(__file__).resolve().parents[1]


def centroid_line(voxels, us_from_ijk, tip, d, radius_mm, margin_mm, iterations, dr_db=50.0):
    """Directions (unit, one per pass) of the centroid line, starting on the line ``tip + s d``.

    Cross-sections use :func:`echoguide.geometry.roll_reference`: e1 toward the probe (-z made
    perpendicular to the shaft), e2 = d x e1."""
    from echoguide.geometry import roll_reference

    g = np.asarray(voxels, dtype=np.float64)
    ijk_from_us = np.linalg.inv(np.asarray(us_from_ijk, dtype=np.float64))
    a = np.arange(-radius_mm, radius_mm + margin_mm + 1e-9, 0.25)
    b = np.arange(-(radius_mm + margin_mm), radius_mm + margin_mm + 1e-9, 0.25)
    A, B = (x.ravel() for x in np.meshgrid(a, b, indexing="ij"))
    p0, out, lift = np.asarray(tip, float).copy(), [], None
    d = np.asarray(d, float) / np.linalg.norm(d)
    for _ in range(iterations):
        e1, e2 = roll_reference(d)
        cents, heights = [], []
        for s in np.arange(3.0, 60.0, 0.5):
            pts = p0 + s * d + A[:, None] * e1 + B[:, None] * e2
            ijk = (ijk_from_us @ np.c_[pts, np.ones(len(pts))].T)[:3]
            val = map_coordinates(g, ijk[::-1], order=1, mode="constant", cval=np.nan)
            if np.isnan(val).mean() > 0.2:
                break  # the field's edge
            val = np.nan_to_num(val)
            if val.max() < 100:
                continue  # no echo on this cross-section
            w = 10 ** ((val / 255.0 - 1.0) * dr_db / 20.0)
            ca, cb = float((A * w).sum() / w.sum()), float((B * w).sum() / w.sum())
            cents.append(p0 + s * d + ca * e1 + cb * e2)
            heights.append(ca)
        if len(cents) < 10:
            return out
        cents = np.array(cents)
        mu = cents.mean(axis=0)
        _, _, vt = np.linalg.svd(cents - mu)
        nd = vt[0] * np.sign(vt[0] @ d)
        if lift is None:
            lift = float(np.mean(heights))
        axis_pt = mu - lift * roll_reference(nd)[0]
        p0 = axis_pt + float((p0 - axis_pt) @ nd) * nd
        d = nd
        out.append(d)
    return out


def _angle_deg(a, b):
    from echoguide.geometry import line_angle_rad

    return math.degrees(float(line_angle_rad(a, b)))


def _stats(v):
    v = np.asarray([x for x in v if x is not None], float)
    if v.size == 0:
        return {"n": 0, "rms_deg": None, "max_deg": None}
    return {"n": int(v.size), "rms_deg": round(float(np.sqrt((v ** 2).mean())), 2), "max_deg": round(float(v.max()), 2)}


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT / "src"))
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.validation import load_labelled_folder

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folder", default=str(ROOT / "validation" / "physics" / "volumes"))
    ap.add_argument("--margins", type=float, nargs="+", default=[1.5, 3.0, 5.0],
                    help="cylinder radius beyond the shaft's (mm)")
    ap.add_argument("--iterations", type=int, default=6)
    args = ap.parse_args(argv)
    if args.iterations < 1:
        ap.error("--iterations must be >= 1")
    vols = [lv for lv in load_labelled_folder(args.folder) if lv.instrument is not None]
    per, tracker_err = {}, []
    for lv in vols:
        lab = lv.instrument
        row = {}
        for m in args.margins:
            dirs = centroid_line(lv.volume.voxels, lv.volume.us_from_ijk, lab.tip_mm, lab.direction,
                                 0.5 * lab.diameter_mm, m, args.iterations)
            row[str(m)] = None if not dirs else {"truth_centred": round(_angle_deg(dirs[0], lab.direction), 2),
                                                 "converged": round(_angle_deg(dirs[-1], lab.direction), 2)}
        pose = InstrumentTracker(InstrumentModel(diameter_mm=lab.diameter_mm, markers=lab.markers)).detect(lv.volume)
        row["tracker"] = round(_angle_deg(pose.direction, lab.direction), 2) if pose.found else None
        tracker_err.append(row["tracker"])
        per[lv.name] = row
    summary = {}
    for m in args.margins:
        rows = [r[str(m)] for r in per.values() if r[str(m)] is not None]
        summary[f"margin_{m}_mm"] = {"truth_centred": _stats([r["truth_centred"] for r in rows]),
                                     "converged": _stats([r["converged"] for r in rows])}
    found = [n for n, r in per.items() if r["tracker"] is not None]
    summary["tracker_on_found"] = _stats(tracker_err)
    summary["converged_on_the_same_volumes"] = {
        f"margin_{m}_mm": _stats([per[n][str(m)]["converged"] for n in found if per[n][str(m)] is not None])
        for m in args.margins}
    print(json.dumps({"benchmark": "physics_echo_line", "folder": args.folder, "volumes": len(vols),
                      "iterations": args.iterations, "summary": summary, "per_volume": per}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
