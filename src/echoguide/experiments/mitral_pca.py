"""Principal components of the mitral annulus motion (thesis section 4.1.3, Fig. 4.3), measured in the images.

The thesis imaged one beat of a human mitral valve at 25 volumes/s (20
volumes), found the annulus in every volume (50 manually segmented points,
averaged into the centroid) and ran a PCA of the centroid's 3-D trajectory.
Here the position comes from the images too: the simulator renders one beat
of the beating heart (:class:`echoguide.sim.BeatingHeartScene`, 25 volumes/s,
75 bpm gives the thesis' 20 volumes) and echoguide's own X-target tracker
(:class:`echoguide.track.target.TargetTracker`) finds the X fiducial that the
annuloplasty ring carries, as a live run would: it detects the X in the first
volume (whole-volume search, no hint), then updates from its previous pose in
every following volume (re-detecting by itself after a loss). The volumes
where it has no pose are counted (``n_lost``) and left out of its PCA. The
PCA of the **tracked** positions is the result.

Beside it, as a reference and not as the result, is the PCA of the ground
truth at the same times: the simulator's true X position
(``FrameTruth.target_position_mm``), which is the point the tracker measures.
(The X rides rigidly on the annulus, a fixed offset from its centre, so its
motion is the annulus centroid's; the centroid's eigenvalues are recorded too
and are the same.) The tracking error (distance tracked - true per volume:
RMS, max, its mean offset and its spread) shows how the two PCAs relate: a
constant offset does not change a covariance; the spread ``s`` (the RMS of the
error about its mean) moves every eigenvalue by at most
``2 sqrt(lambda_1) s + s^2`` (Weyl's inequality and Cauchy-Schwarz), which is
reported as ``eigenvalue_bound_mm2``. (Over the volumes where the X was found: the tracked PCA
leaves the lost ones out, so the bound is to the truth's PCA over the same volumes,
``eigenvalues_truth_at_found_mm2``; with none lost that is ``eigenvalues_truth_mm2``.)

The 1-D approximation is the projection on PC1; its error is the distance
from each position to its projection (for the tracked and for the true
positions, each on its own PC1).

Note. The thesis' eigenvalues (21.75, 5.49, 2.97 mm^2) themselves fix the
RMS distance of the centroids from the PC1 line at
sqrt(5.49 + 2.97) = 2.9 mm; its reported 1.4 mm RMS cannot come from the
same PCA. The simulated motion follows the thesis' eigenvalues, so it gives
~2.9 mm, not 1.4 mm; the table says so.

The simulated motion was built from the thesis' eigenvalues (over the
continuous cycle); what is measured here is that motion as the tracker sees
it in 20 rendered volumes, not a new measurement of a human valve.

Outputs (``out_dir``, atomically): ``mitral_pca.json``, ``mitral_pca.md``,
``fig4_3_mitral_pca.png``.
"""

from __future__ import annotations

import math
import numbers
import sys
from dataclasses import dataclass

import numpy as np

from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, thesis_figures, write_bytes_atomic
from echoguide.io import write_json_atomic

__all__ = ["MitralPcaResult", "TrackedBeat", "track_fiducial_over_beat", "run_mitral_pca_experiment"]

RATE_HZ = 25.0  # the thesis' volume rate (section 4.1.3)


@dataclass(frozen=True)
class MitralPcaResult:
    summary: dict
    paths: dict

    def summary_text(self) -> str:
        s = self.summary
        th = s["thesis"]

        def ev(v):
            return ", ".join(f"{x:.2f}" for x in v)

        return (f"tracked X ({s['volumes'] - s['n_lost']}/{s['volumes']} volumes, {s['n_lost']} lost): eigenvalues "
                f"{ev(s['eigenvalues_mm2'])} mm^2, PC1 {100 * s['pc1_explained']:.1f} %, 1-D error RMS "
                f"{s['pc1_rms_error_mm']:.2f} / max {s['pc1_max_error_mm']:.2f} mm | ground truth "
                f"{ev(s['eigenvalues_truth_mm2'])} mm^2, PC1 {100 * s['pc1_explained_truth']:.1f} %, RMS "
                f"{s['pc1_rms_error_truth_mm']:.2f} / max {s['pc1_max_error_truth_mm']:.2f} mm | thesis "
                f"{ev(th['eigenvalues_mm2'])} mm^2, {100 * th['pc1_explained']:.0f} %, {th['pc1_rms_error_mm']} / "
                f"{th['pc1_max_error_mm']} mm | tracking error RMS {s['tracking_rms_error_mm']:.2f}, max "
                f"{s['tracking_max_error_mm']:.2f} mm")


@dataclass(frozen=True)
class TrackedBeat:
    """The tracker's X positions over a beat and the true ones (us frame, mm).

    ``tracked_mm`` is NaN where the tracker had no pose (``statuses[i] == "lost"``).
    """

    times_s: np.ndarray
    tracked_mm: np.ndarray
    truth_mm: np.ndarray
    statuses: tuple

    @property
    def found(self) -> np.ndarray:
        return np.array([st != "lost" for st in self.statuses], dtype=bool)


def _no_instrument(t_s: float):
    """The thesis' volumes of the valve had no instrument in them."""
    return None


def track_fiducial_over_beat(scene, times_s, *, tracker=None, on_volume=None) -> TrackedBeat:
    """Render ``scene`` at each time, track its X fiducial as a live run would, and keep the truth.

    The first volume is searched whole (:meth:`TargetTracker.detect`); each later one with
    :meth:`TargetTracker.update` from the previous pose (which re-detects after a loss).
    ``on_volume(k)`` is called after each volume (progress).
    """
    from echoguide.track.target import TargetTracker

    tracker = TargetTracker() if tracker is None else tracker
    times = np.asarray(times_s, dtype=float)
    tracked = np.full((len(times), 3), np.nan)
    truth = np.full((len(times), 3), np.nan)
    statuses = []
    for k, t in enumerate(times):
        sim = scene.simulate(float(t), k)
        if sim.truth.target_position_mm is None:
            raise ValueError("the scene has no X target to track (with_target=False?)")
        truth[k] = sim.truth.target_position_mm
        pose = tracker.detect(sim.volume) if k == 0 else tracker.update(sim.volume)
        statuses.append(pose.status)
        if pose.found:
            tracked[k] = pose.position_mm
        if on_volume is not None:
            on_volume(k)
    return TrackedBeat(times, tracked, truth, tuple(statuses))


def _pca(points: np.ndarray) -> dict:
    """PCA of (m, 3) positions: eigenvalues (n-1 covariance, descending), axes (rows), projections, 1-D errors."""
    centred = points - points.mean(axis=0)
    cov = centred.T @ centred / (len(points) - 1)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, axes = evals[order], evecs[:, order].T
    for k in range(3):  # a deterministic sign: the largest component of each axis positive
        if axes[k, np.argmax(np.abs(axes[k]))] < 0:
            axes[k] = -axes[k]
    return _with_axes(centred, evals, axes)


def _with_axes(centred, evals, axes) -> dict:
    proj = centred @ axes.T
    err = np.linalg.norm(centred - np.outer(proj[:, 0], axes[0]), axis=1)
    return {"evals": evals, "axes": axes, "proj": proj, "err": err}


def _aligned(ref: dict, other: dict) -> dict:
    """``other`` with each axis' sign flipped to point as ``ref``'s (for side-by-side plots)."""
    flip = np.where(np.sum(ref["axes"] * other["axes"], axis=1) < 0, -1.0, 1.0)
    axes = other["axes"] * flip[:, None]
    return {**other, "axes": axes, "proj": other["proj"] * flip[None, :]}


def _figures(p: dict) -> dict:
    e = p["evals"]
    return {"eigenvalues_mm2": e.round(3).tolist(), "pc1_explained": float(e[0] / e.sum()),
            "pc1_rms_error_mm": float(np.sqrt(np.mean(p["err"] ** 2))), "pc1_max_error_mm": float(p["err"].max())}


def _rows(a: np.ndarray) -> list:
    return [None if not np.all(np.isfinite(r)) else [round(float(v), 3) for v in r] for r in a]


def run_mitral_pca_experiment(out_dir, *, bpm: float = 75.0, volumes_per_beat: int | None = None, seed: int = 0,
                              progress: bool = True) -> MitralPcaResult:
    """One beat at 25 volumes/s (75 bpm gives the thesis' 20 volumes): PCA of the tracked X fiducial.

    Parameters
    ----------
    out_dir : str or os.PathLike
    bpm : heart rate in [20, 200].
    volumes_per_beat : default ``round(25 * 60 / bpm)`` (25 volumes/s); at least 4.
    seed : scene, speckle and rhythm seed (>= 0); same seed, same result.
    progress : show a tqdm progress bar (on stderr) over the volumes.
    """
    if isinstance(bpm, bool) or not isinstance(bpm, numbers.Real):
        raise TypeError(f"bpm must be a number, got {type(bpm).__name__}")
    if not (20.0 <= float(bpm) <= 200.0):
        raise ValueError(f"bpm must be in [20, 200], got {bpm}")
    bpm = float(bpm)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if not isinstance(progress, (bool, np.bool_)):
        raise TypeError(f"progress must be a bool, got {type(progress).__name__}")
    rr = 60.0 / bpm
    if volumes_per_beat is not None and (isinstance(volumes_per_beat, bool)
                                         or not isinstance(volumes_per_beat, numbers.Integral)):
        raise TypeError(f"volumes_per_beat must be an int, got {type(volumes_per_beat).__name__}")
    n = int(volumes_per_beat) if volumes_per_beat is not None else int(round(rr * RATE_HZ))
    if n < 4:
        raise ValueError(f"need at least 4 volumes per beat, got {n}")
    out = prepare_out_dir(out_dir)

    from tqdm import tqdm

    from echoguide.sim import BeatingHeartScene

    with tqdm(total=n, desc="mitral-pca", unit="vol", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        scene = BeatingHeartScene(bpm=bpm, duration_s=10.0, seed=int(seed), instrument_pose=_no_instrument)
        t0 = float(scene.rhythm.r_peaks_s[1])
        times = t0 + np.arange(n) * rr / n
        beat = track_fiducial_over_beat(scene, times, on_volume=lambda k: bar.update())
    found = beat.found
    m = int(found.sum())
    n_lost = n - m
    if m < 4:
        raise RuntimeError(f"the tracker found the X in only {m} of {n} volumes (statuses "
                           f"{''.join('.' if s == 'lost' else 't' for s in beat.statuses)}): no PCA")

    trk = _pca(beat.tracked_mm[found])
    tru = _aligned(trk, _pca(beat.truth_mm))
    centroid = np.array([scene.annulus_center_at(float(t)) for t in times])
    cen = _pca(centroid)
    # tracking error over the volumes with a pose
    e = beat.tracked_mm[found] - beat.truth_mm[found]
    dist = np.linalg.norm(e, axis=1)
    offset = e.mean(axis=0)
    spread = float(np.sqrt(np.sum((e - offset) ** 2) / (m - 1)))
    # Weyl + Cauchy-Schwarz: |lambda_k(tracked) - lambda_k(truth)| <= 2 sqrt(lambda_1) s + s^2 over the same volumes
    tru_found = _pca(beat.truth_mm[found])
    bound = 2.0 * math.sqrt(float(tru_found["evals"][0])) * spread + spread ** 2
    angles = [math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b)))))) for a, b in zip(trk["axes"], tru["axes"])]

    thesis = thesis_figures("mitral_motion")
    ft, fg = _figures(trk), _figures(tru)
    summary = {
        "bpm": bpm, "seed": int(seed), "rate_hz": RATE_HZ, "volumes": n, "n_lost": n_lost,
        "n_found": m, "statuses": list(beat.statuses),
        **ft,
        "eigenvalues_truth_mm2": fg["eigenvalues_mm2"], "pc1_explained_truth": fg["pc1_explained"],
        "pc1_rms_error_truth_mm": fg["pc1_rms_error_mm"], "pc1_max_error_truth_mm": fg["pc1_max_error_mm"],
        "eigenvalues_annulus_centroid_mm2": cen["evals"].round(3).tolist(),
        "tracking_rms_error_mm": float(np.sqrt(np.mean(dist ** 2))), "tracking_max_error_mm": float(dist.max()),
        "tracking_mean_offset_mm": offset.round(3).tolist(), "tracking_error_spread_mm": spread,
        "eigenvalues_truth_at_found_mm2": tru_found["evals"].round(3).tolist(), "eigenvalue_bound_mm2": bound,
        "principal_axis_angles_deg": [round(a, 3) for a in angles],
        "rms_error_implied_by_thesis_eigenvalues_mm": math.sqrt(sum(thesis["eigenvalues_mm2"][1:])),
        "principal_axes_us": trk["axes"].round(4).tolist(), "principal_axes_truth_us": tru["axes"].round(4).tolist(),
        "times_s": [round(float(t), 6) for t in times],
        "tracked_positions_mm": _rows(beat.tracked_mm), "true_positions_mm": _rows(beat.truth_mm),
        "thesis": thesis,
    }
    paths = {"json": out / "mitral_pca.json", "markdown": out / "mitral_pca.md",
             "fig4_3": out / "fig4_3_mitral_pca.png"}
    write_bytes_atomic(paths["fig4_3"], _plot(times - t0, found, trk, tru, beat, summary))
    write_bytes_atomic(paths["markdown"], _markdown(summary).encode("utf-8"))
    write_json_atomic(paths["json"], {
        "experiment": "mitral-pca",
        "notes": ("PCA of the X fiducial's positions found by echoguide's target tracker in one simulated beat "
                  "(the result), beside the PCA of the simulator's true X positions at the same times (the "
                  "reference) and the thesis' Fig. 4.3. mm, mm^2, s, us frame; null where the tracker had no pose."),
        **summary})
    return MitralPcaResult(summary, {k: str(v) for k, v in paths.items()})


def _markdown(s: dict) -> str:
    th = s["thesis"]

    def ev(v):
        return ", ".join(f"{x:.2f}" for x in v)

    return "\n".join([
        "# Mitral annulus motion PCA (thesis Fig. 4.3)", "",
        f"One beat at {s['bpm']:g} bpm, {s['volumes']} volumes at {s['rate_hz']:g} volumes/s of the simulated "
        f"beating heart (seed {s['seed']}, no instrument in the field). The X fiducial on the annuloplasty ring "
        f"was found by echoguide's target tracker (detected in the first volume, then tracked from its previous "
        f"pose) in {s['n_found']} of {s['volumes']} volumes ({s['n_lost']} lost). The result is the PCA of the "
        "tracked positions; the ground truth (the simulator's true X positions at the same times) is the "
        "reference.", "",
        "| figure | tracked (result) | ground truth | thesis |", "|---|---|---|---|",
        f"| eigenvalues (mm^2) | {ev(s['eigenvalues_mm2'])} | {ev(s['eigenvalues_truth_mm2'])} | "
        f"{', '.join(str(v) for v in th['eigenvalues_mm2'])} |",
        f"| PC1 explained variance | {100 * s['pc1_explained']:.1f} % | {100 * s['pc1_explained_truth']:.1f} % | "
        f"{100 * th['pc1_explained']:.0f} % |",
        f"| 1-D approximation RMS error (mm) | {s['pc1_rms_error_mm']:.2f} | {s['pc1_rms_error_truth_mm']:.2f} | "
        f"{th['pc1_rms_error_mm']} |",
        f"| 1-D approximation max error (mm) | {s['pc1_max_error_mm']:.2f} | {s['pc1_max_error_truth_mm']:.2f} | "
        f"{th['pc1_max_error_mm']} |", "",
        f"Tracking error (tracked - true X, {s['n_found']} volumes): RMS {s['tracking_rms_error_mm']:.2f} mm, max "
        f"{s['tracking_max_error_mm']:.2f} mm; mean offset "
        f"({', '.join(f'{v:.2f}' for v in s['tracking_mean_offset_mm'])}) mm, which does not change a covariance; "
        f"spread about it s = {s['tracking_error_spread_mm']:.3f} mm, which "
        f"bounds every eigenvalue's difference from the ground truth by 2 sqrt(lambda_1) s + s^2 = "
        f"{s['eigenvalue_bound_mm2']:.2f} mm^2. Angles between the tracked and true principal axes: "
        f"{', '.join(f'{a:.1f}' for a in s['principal_axis_angles_deg'])} degrees.", "",
        "The X rides rigidly on the annulus, so the true X's eigenvalues are the annulus centroid's "
        f"({ev(s['eigenvalues_annulus_centroid_mm2'])} mm^2). The simulated motion was built from the thesis' "
        "eigenvalues as variances over the continuous cycle; over these volumes (covariance normalised by n - 1, "
        "the rhythm's phase not uniform in time) its true eigenvalues are "
        f"{', '.join(f'{a / b:.2f}' for a, b in zip(s['eigenvalues_truth_mm2'], th['eigenvalues_mm2']))} times "
        "the thesis'.", "",
        f"The thesis' own eigenvalues imply an RMS error of sqrt(5.49 + 2.97) = "
        f"{s['rms_error_implied_by_thesis_eigenvalues_mm']:.2f} mm for the 1-D approximation; its 1.4 mm "
        "cannot come from the same PCA, so we match the eigenvalues and report the error they imply.", ""])


def _plot(t, found, trk: dict, tru: dict, beat: TrackedBeat, s: dict) -> bytes:
    fig = new_figure(8.0, 3.4)
    ax = fig.add_subplot(1, 2, 1)
    frac = np.asarray(s["eigenvalues_mm2"]) / sum(s["eigenvalues_mm2"])
    proj = np.full((len(t), 3), np.nan)
    proj[found] = trk["proj"]
    for k in range(3):
        line, = ax.plot(t, proj[:, k], "-o", ms=3, label=f"PC{k + 1} tracked ({100 * frac[k]:.0f} %)")
        ax.plot(t, tru["proj"][:, k], "--", lw=1, color=line.get_color(), alpha=0.7)
    ax.plot([], [], "k--", lw=1, alpha=0.7, label="ground truth")
    if not found.all():
        ax.plot(t[~found], np.zeros(int((~found).sum())), "kx", label="lost")
    ax.set_xlabel("time in the cycle (s)")
    ax.set_ylabel("displacement (mm)")
    ax.set_title(f"Tracked X on its principal components ({s['n_lost']} lost)", fontsize=9)
    ax.legend(fontsize=7)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    p, q = beat.tracked_mm, beat.truth_mm
    ax3.plot(p[:, 0], p[:, 1], p[:, 2], "-o", ms=3, label="tracked")
    ax3.plot(q[:, 0], q[:, 1], q[:, 2], "--", lw=1, label="ground truth")
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.legend(fontsize=7)
    ax3.set_title(f"X trajectory (us frame); tracking RMS {s['tracking_rms_error_mm']:.2f} mm", fontsize=9)
    return png_bytes(fig)
