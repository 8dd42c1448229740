"""What ``echoguide validate`` writes: a markdown table and PNG montages with the found and true axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from echoguide.validation.evaluate import AXIS_SPAN_MM, VolumeResult
from echoguide.validation.labels import LabelledVolume

__all__ = ["markdown_table", "write_montages"]


def _f(x, nd=2):
    return "" if x is None else f"{x:.{nd}f}"


def markdown_table(results: list[VolumeResult], summary: dict) -> str:
    """Per-volume errors, then the summary per field of view (with the RANSAC peer)."""
    lines = ["# echoguide validate", "",
             "| volume | fov | instrument | found | angle (deg) | axis offset (mm) | tip (mm) | tip from | roll (deg) "
             "| NCC | RANSAC angle (deg) | RANSAC offset (mm) | target | target err (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        e, p = r.instrument, r.ransac
        inst = ("markers" if r.has_markers else "yes") if r.has_instrument else "none"
        found = ("yes" if r.instrument_found else "no") if r.has_instrument else (
            "FALSE POSE" if r.instrument_found else "-")
        tgt = ("found" if r.target_found else "missed") if r.has_target else (
            "FALSE POSE" if r.target_found else "-")
        lines.append(f"| {r.name} | {r.field_of_view} | {inst} | {found} | {_f(e and e.angle_deg)} | "
                     f"{_f(e and e.axis_offset_mm)} | {_f(e and e.tip_mm)} | {r.tip_source if e else ''} | "
                     f"{_f(e and e.roll_deg, 1)} | {_f(r.ncc) if r.instrument_found else ''} | "
                     f"{_f(p and p.angle_deg)} | {_f(p and p.axis_offset_mm)} | {tgt} | {_f(r.target_mm)} |")
    keys = ("volumes", "instrument_volumes", "detected_fraction", "angle_rms_deg", "angle_max_deg",
            "axis_offset_max_mm", "tip_rms_mm", "roll_rms_deg", "markers_found_fraction", "false_poses",
            "target_volumes", "target_detected_fraction", "target_rms_mm", "target_false_poses")
    kinds = list(summary)
    lines += ["", "## Summary", "", "| figure | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join("" if summary[c].get(k) is None else str(summary[c][k])
                                              for c in kinds) + " |")
    for k in ("detected_fraction", "angle_rms_deg", "angle_max_deg", "axis_offset_max_mm", "tip_rms_mm"):
        lines.append(f"| RANSAC peer {k} | " + " | ".join(
            "" if summary[c]["ransac"].get(k) is None else str(summary[c]["ransac"][k]) for c in kinds) + " |")
    return "\n".join(lines) + "\n"


def _draw_line(ax, tip, d, proj, style, label):
    if tip is None:
        return
    t, d = np.asarray(tip), np.asarray(d)
    e = t + AXIS_SPAN_MM * 1.5 * d
    i, j = proj
    ax.plot([t[i], e[i]], [t[j], e[j]], style, lw=1.0, label=label)
    ax.plot([t[i]], [t[j]], style[0] + "o", ms=3)


def write_montages(out_dir, volumes: list[LabelledVolume], results: list[VolumeResult], *,
                   per_page: int = 8) -> list[Path]:
    """PNG pages of maximum-intensity projections (along y: x-z; along z: x-y) per volume, with the true axis
    (green), the tracker's (red) and the RANSAC peer's (yellow, dashed), and the X target (cyan: true, magenta:
    found). Returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for page in range(0, len(volumes), per_page):
        chunk = list(zip(volumes[page:page + per_page], results[page:page + per_page]))
        fig, axs = plt.subplots(len(chunk), 2, figsize=(8, 2.6 * len(chunk)), squeeze=False)
        for row, (lv, r) in enumerate(chunk):
            vol = lv.volume
            vox = np.asarray(vol.voxels, dtype=np.float32)
            nz, ny, nx = vox.shape
            corners = vol.us_from_ijk_points(np.array([[0, 0, 0], [nx - 1, ny - 1, nz - 1]], float))
            (x0, y0, z0), (x1, y1, z1) = corners
            lo, hi = float(vox.min()), float(vox.max()) or 1.0
            for col, (axis, proj, ext) in enumerate(((1, (0, 2), [x0, x1, z1, z0]), (0, (0, 1), [x0, x1, y1, y0]))):
                ax = axs[row, col]
                ax.imshow(vox.max(axis=axis), cmap="gray", extent=ext, vmin=lo, vmax=hi, aspect="equal")
                if lv.instrument is not None:
                    _draw_line(ax, lv.instrument.tip_mm, lv.instrument.direction, proj, "g-", "truth")
                _draw_line(ax, r.found_tip_mm, r.found_direction, proj, "r-", "echoguide")
                _draw_line(ax, r.ransac_tip_mm, r.ransac_direction, proj, "y--", "RANSAC")
                if lv.target is not None:
                    ax.plot([lv.target.position_mm[proj[0]]], [lv.target.position_mm[proj[1]]], "c+", ms=9)
                if r.found_target_mm is not None:
                    ax.plot([r.found_target_mm[proj[0]]], [r.found_target_mm[proj[1]]], "mx", ms=7)
                ax.set_xlim(ext[0], ext[1])
                ax.set_ylim(ext[2], ext[3])
                ax.tick_params(labelsize=6)
                ax.set_title(f"{lv.name}  ({'x-z' if col == 0 else 'x-y'} MIP, mm)", fontsize=7)
        # one legend per page from proxies: a page's first volume may have nothing drawn (no instrument, none found)
        keys = [Line2D([], [], color="g", ls="-", label="truth"), Line2D([], [], color="r", ls="-", label="echoguide"),
                Line2D([], [], color="y", ls="--", label="RANSAC"),
                Line2D([], [], color="c", marker="+", ls="", label="target (truth)"),
                Line2D([], [], color="m", marker="x", ls="", label="target (found)")]
        axs[0, 0].legend(handles=keys, fontsize=6, loc="lower left")
        fig.tight_layout()
        path = out_dir / f"montage_{page // per_page + 1:02d}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    return paths
