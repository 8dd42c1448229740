"""Principal components of the mitral annulus motion (thesis section 4.1.3, Fig. 4.3).

The thesis segmented 50 points around the annulus in each of the 20
volumes of one beat (25 volumes/s), averaged them into the annulus
centroid, and ran a PCA of the centroid's 3-D trajectory. Here the same
procedure runs on the simulated beating heart
(:class:`echoguide.sim.BeatingHeartScene`): 50 points on the annulus ring
at each volume's time, each with a manual-segmentation error (isotropic
Gaussian, ``segmentation_sd_mm``, default 0.5 mm), averaged; PCA of the 20
centroids; the 1-D approximation is the projection on PC1, and its error
is the distance from each centroid to its projection.

Note. The thesis' eigenvalues (21.75, 5.49, 2.97 mm^2) themselves fix the
RMS distance of the centroids from the PC1 line at
sqrt(5.49 + 2.97) = 2.9 mm; its reported 1.4 mm RMS cannot come from the
same PCA. Our simulated motion matches the eigenvalues, so it reproduces
2.9 mm, not 1.4 mm; the table says so.

Outputs (``out_dir``, atomically): ``mitral_pca.json``, ``mitral_pca.md``,
``fig4_3_mitral_pca.png``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, thesis_figures, write_bytes_atomic
from echoguide.io import write_json_atomic

__all__ = ["MitralPcaResult", "annulus_centroids", "run_mitral_pca_experiment"]


@dataclass(frozen=True)
class MitralPcaResult:
    summary: dict
    paths: dict

    def summary_text(self) -> str:
        s = self.summary
        return (f"PC1 explains {100 * s['pc1_explained']:.1f} % (thesis {100 * s['thesis']['pc1_explained']:.0f} %); "
                f"eigenvalues {', '.join(f'{v:.2f}' for v in s['eigenvalues_mm2'])} mm^2; 1-D approximation error "
                f"RMS {s['pc1_rms_error_mm']:.2f} mm, max {s['pc1_max_error_mm']:.2f} mm (thesis "
                f"{s['thesis']['pc1_rms_error_mm']}, {s['thesis']['pc1_max_error_mm']})")


def annulus_centroids(scene, times_s, *, n_points: int = 50, segmentation_sd_mm: float = 0.5,
                      rng: np.random.Generator | None = None) -> np.ndarray:
    """Centroid (scene frame, mm) of ``n_points`` segmented annulus points at each time; shape (n, 3)."""
    if n_points < 3:
        raise ValueError(f"n_points must be >= 3, got {n_points}")
    rng = np.random.default_rng(0) if rng is None else rng
    ang = 2 * np.pi * np.arange(n_points) / n_points
    ring = scene.annulus_radius_mm * np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n_points)])
    out = np.empty((len(times_s), 3))
    for i, t in enumerate(times_s):
        pts = scene.annulus_center_at(float(t)) + ring + rng.normal(0.0, segmentation_sd_mm, ring.shape)
        out[i] = pts.mean(axis=0)
    return out


def run_mitral_pca_experiment(out_dir, *, bpm: float = 75.0, volumes_per_beat: int | None = None,
                              segmentation_sd_mm: float = 0.5, seed: int = 0) -> MitralPcaResult:
    """One beat at 25 volumes/s (75 bpm gives the thesis' 20 volumes), PCA of the annulus centroid."""
    from echoguide.sim import BeatingHeartScene

    if not (20.0 <= bpm <= 200.0):
        raise ValueError(f"bpm must be in [20, 200], got {bpm}")
    out = prepare_out_dir(out_dir)
    scene = BeatingHeartScene(bpm=bpm, duration_s=10.0, seed=seed)
    rr = 60.0 / bpm
    n = int(volumes_per_beat) if volumes_per_beat is not None else int(round(rr * 25.0))
    if n < 4:
        raise ValueError(f"need at least 4 volumes per beat, got {n}")
    t0 = float(scene.rhythm.r_peaks_s[1])
    times = t0 + np.arange(n) * rr / n
    c = annulus_centroids(scene, times, segmentation_sd_mm=segmentation_sd_mm, rng=np.random.default_rng(seed))
    centred = c - c.mean(axis=0)
    cov = centred.T @ centred / (n - 1)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    proj = centred @ evecs
    resid = centred - np.outer(proj[:, 0], evecs[:, 0])
    err = np.linalg.norm(resid, axis=1)
    thesis = thesis_figures("mitral_motion")
    summary = {"bpm": float(bpm), "volumes": n, "points_per_volume": 50, "segmentation_sd_mm": segmentation_sd_mm,
               "eigenvalues_mm2": evals.round(3).tolist(), "pc1_explained": float(evals[0] / evals.sum()),
               "pc1_rms_error_mm": float(np.sqrt(np.mean(err ** 2))), "pc1_max_error_mm": float(err.max()),
               "rms_error_implied_by_thesis_eigenvalues_mm": math.sqrt(sum(thesis["eigenvalues_mm2"][1:])),
               "principal_axes_scene": evecs.T.round(4).tolist(), "centroids_mm": c.round(3).tolist(),
               "thesis": thesis}
    paths = {"json": out / "mitral_pca.json", "markdown": out / "mitral_pca.md",
             "fig4_3": out / "fig4_3_mitral_pca.png"}
    write_bytes_atomic(paths["fig4_3"], _plot(times - t0, proj, summary))
    md = ["# Mitral annulus motion PCA (thesis Fig. 4.3)", "",
          f"One beat at {bpm:g} bpm, {n} volumes at 25 volumes/s, 50 annulus points per volume with "
          f"{segmentation_sd_mm:g} mm segmentation error, simulated beating heart (seed {seed}).", "",
          "| figure | echoguide | thesis |", "|---|---|---|",
          f"| eigenvalues (mm^2) | {', '.join(f'{v:.2f}' for v in evals)} | "
          f"{', '.join(str(v) for v in thesis['eigenvalues_mm2'])} |",
          f"| PC1 explained variance | {100 * summary['pc1_explained']:.1f} % | {100 * thesis['pc1_explained']:.0f} % |",
          f"| 1-D approximation RMS error (mm) | {summary['pc1_rms_error_mm']:.2f} | {thesis['pc1_rms_error_mm']} |",
          f"| 1-D approximation max error (mm) | {summary['pc1_max_error_mm']:.2f} | {thesis['pc1_max_error_mm']} |", "",
          f"The thesis' own eigenvalues imply an RMS error of sqrt(5.49 + 2.97) = "
          f"{summary['rms_error_implied_by_thesis_eigenvalues_mm']:.2f} mm for the 1-D approximation; its 1.4 mm "
          "cannot come from the same PCA, so we match the eigenvalues and report the error they imply.", ""]
    write_bytes_atomic(paths["markdown"], "\n".join(md).encode("utf-8"))
    write_json_atomic(paths["json"], {"experiment": "mitral-pca", **summary})
    return MitralPcaResult(summary, {k: str(v) for k, v in paths.items()})


def _plot(t, proj, summary) -> bytes:
    fig = new_figure(7.5, 3.2)
    ax = fig.add_subplot(1, 2, 1)
    frac = np.asarray(summary["eigenvalues_mm2"]) / sum(summary["eigenvalues_mm2"])
    for k in range(3):
        ax.plot(t, proj[:, k], "-o", ms=3, label=f"PC{k + 1} ({100 * frac[k]:.0f} %)")
    ax.set_xlabel("time in the cycle (s)")
    ax.set_ylabel("displacement (mm)")
    ax.set_title("Annulus centroid on its principal components", fontsize=9)
    ax.legend(fontsize=8)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    c = np.asarray(summary["centroids_mm"])
    ax3.plot(c[:, 0], c[:, 1], c[:, 2], "-o", ms=3)
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.set_title("Centroid trajectory (scene frame)", fontsize=9)
    return png_bytes(fig)
