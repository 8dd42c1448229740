"""mitral-pca (thesis Fig. 4.3): PCA of the X fiducial tracked in one simulated beat, against the ground truth.

Tolerances. What the tracker's error does to a PCA: a constant offset changes no covariance; the
error's spread s (RMS about its mean) moves every eigenvalue by at most 2 sqrt(lambda_1) s + s^2
(Weyl's inequality, the cross term bounded by Cauchy-Schwarz) and turns PC1 by at most
asin(2 (2 sqrt(lambda_1) s + s^2) / (lambda_1 - lambda_2)) (Davis-Kahan, Yu-Wang-Samworth form). The
tracker's spread in these volumes measured 0.047-0.079 mm when written (seeds 0-2 at 60, 75 and 120
bpm; 0.047 mm for the default run), its RMS error 0.09-0.36 mm and its max error <= 0.48 mm, with
no volume lost. The tests allow a spread of ``SPREAD_MAX_MM`` = 0.15 mm (about twice the largest
measured) and derive the eigenvalue and axis tolerances from it with the bounds above (~1.5 mm^2
and ~10 degrees for the default run, against measured differences <= 0.03 mm^2 and 0.5 degrees).
The RMS / max tracking error may reach 0.5 / 1.0 mm (the beating-heart target tests' requirement is
a median <= 0.5 mm and a max <= 2 mm, with an instrument in the field; here there is none).
"""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from echoguide.cli import main
from echoguide.experiments.mitral_pca import run_mitral_pca_experiment

SPREAD_MAX_MM = 0.15
TRACK_RMS_MAX_MM = 0.5
TRACK_MAX_MM = 1.0


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """``echoguide experiment mitral-pca --json`` once for the module: (printed payload, mitral_pca.json, folder)."""
    out = tmp_path_factory.mktemp("mpca")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["experiment", "mitral-pca", "--json", "--out", str(out)])
    assert rc == 0
    payload = json.loads(buf.getvalue())
    return payload, json.loads((out / "mitral_pca.json").read_text()), out


def test_tracked_pca_agrees_with_the_ground_truth(cli_run):
    _, s, _ = cli_run
    assert s["volumes"] == 20  # 75 bpm at 25 volumes/s, as the thesis' one beat
    assert s["n_lost"] == 0, s["statuses"]
    assert s["statuses"][0] == "tracking"  # detected in the first volume, without a hint
    assert all(p is not None for p in s["tracked_positions_mm"])
    # the tracker against the truth, volume by volume
    err = np.linalg.norm(np.array(s["tracked_positions_mm"]) - np.array(s["true_positions_mm"]), axis=1)
    assert s["tracking_rms_error_mm"] == pytest.approx(math.sqrt(np.mean(err ** 2)), abs=2e-3)
    assert s["tracking_rms_error_mm"] <= TRACK_RMS_MAX_MM
    assert s["tracking_max_error_mm"] <= TRACK_MAX_MM
    assert s["tracking_error_spread_mm"] <= SPREAD_MAX_MM
    # the eigenvalues and PC1's axis within what that spread can do (module docstring)
    truth = np.array(s["eigenvalues_truth_mm2"])
    tracked = np.array(s["eigenvalues_mm2"])
    tol = 2.0 * math.sqrt(truth[0]) * SPREAD_MAX_MM + SPREAD_MAX_MM ** 2
    assert np.all(np.abs(tracked - truth) <= tol), (tracked, truth, tol)
    # ... and within the bound the run reports from its own measured spread (rounding: 3 decimals)
    assert np.all(np.abs(tracked - truth) <= s["eigenvalue_bound_mm2"] + 2e-3)
    assert s["principal_axis_angles_deg"][0] <= math.degrees(math.asin(2.0 * tol / (truth[0] - truth[1])))
    # the true X rides rigidly on the annulus: its PCA is the annulus centroid's
    assert s["eigenvalues_annulus_centroid_mm2"] == pytest.approx(s["eigenvalues_truth_mm2"], abs=2e-3)
    # a PCA's 1-D residual is fixed by its eigenvalues: sqrt((l2 + l3) (n - 1) / n)
    for ev, rms in ((s["eigenvalues_mm2"], s["pc1_rms_error_mm"]),
                    (s["eigenvalues_truth_mm2"], s["pc1_rms_error_truth_mm"])):
        assert rms == pytest.approx(math.sqrt((ev[1] + ev[2]) * 19 / 20), rel=1e-3)
    assert s["pc1_explained"] == pytest.approx(tracked[0] / tracked.sum(), abs=1e-4)


def test_cli_payload_and_files(cli_run):
    payload, s, out = cli_run
    for key in ("eigenvalues_mm2", "eigenvalues_truth_mm2", "pc1_explained", "pc1_explained_truth",
                "pc1_rms_error_mm", "pc1_max_error_mm", "pc1_rms_error_truth_mm", "pc1_max_error_truth_mm",
                "n_lost", "tracking_rms_error_mm", "tracking_max_error_mm"):
        assert payload[key] == s[key], key
    assert payload["thesis"]["eigenvalues_mm2"] == [21.75, 5.49, 2.97]
    assert payload["thesis"]["pc1_rms_error_mm"] == 1.4
    for name, fname in (("json", "mitral_pca.json"), ("markdown", "mitral_pca.md"),
                        ("fig4_3", "fig4_3_mitral_pca.png")):
        assert payload["paths"][name] == str(out / fname)
    assert (out / "fig4_3_mitral_pca.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "fig4_3_mitral_pca.png").stat().st_size > 1000
    md = (out / "mitral_pca.md").read_text()
    assert "| figure | tracked (result) | ground truth | thesis |" in md
    assert "21.75, 5.49, 2.97" in md and "1.4 mm" in md
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_same_seed_same_result(cli_run, tmp_path):
    _, s, _ = cli_run
    again = run_mitral_pca_experiment(tmp_path, seed=0, progress=False).summary
    assert again["tracked_positions_mm"] == s["tracked_positions_mm"]
    assert again["eigenvalues_mm2"] == s["eigenvalues_mm2"]


@pytest.mark.parametrize("kw, exc, match", [
    ({"bpm": 10.0}, ValueError, r"bpm must be in \[20, 200\], got 10"),
    ({"bpm": 250.0}, ValueError, r"bpm must be in \[20, 200\]"),
    ({"bpm": float("nan")}, ValueError, r"bpm must be in \[20, 200\]"),
    ({"bpm": "75"}, TypeError, "bpm must be a number"),
    ({"volumes_per_beat": 3}, ValueError, "at least 4 volumes"),
    ({"seed": -1}, ValueError, "seed must be >= 0"),
])
def test_bad_arguments_raise_before_anything_is_written(tmp_path, kw, exc, match):
    out = tmp_path / "never"
    with pytest.raises(exc, match=match):
        run_mitral_pca_experiment(out, progress=False, **kw)
    assert not out.exists()


def test_volumes_where_the_x_cannot_be_seen_are_counted_lost_and_left_out(tmp_path, monkeypatch):
    """The X's strings without echo for three volumes (0.32-0.40 s): the tracker must report no pose there
    (a pose would be a false one), pick the X up again afterwards, and the PCA uses the other 17."""
    import dataclasses

    import echoguide.sim

    class HiddenX(echoguide.sim.BeatingHeartScene):
        def target_at(self, t_s):
            x = super().target_at(t_s)
            return dataclasses.replace(x, echogenicity=1e-4) if 0.3 <= t_s < 0.42 else x

    monkeypatch.setattr(echoguide.sim, "BeatingHeartScene", HiddenX)
    s = run_mitral_pca_experiment(tmp_path, progress=False).summary
    hidden = [i for i, t in enumerate(s["times_s"]) if 0.3 <= t < 0.42]
    assert hidden == [8, 9, 10]
    assert [i for i, st in enumerate(s["statuses"]) if st == "lost"] == hidden
    assert s["n_lost"] == 3 and s["n_found"] == 17
    assert all(s["tracked_positions_mm"][i] is None for i in hidden)
    assert s["tracking_max_error_mm"] <= TRACK_MAX_MM  # the poses it did report are on the X
    # the tracked PCA is over the 17 volumes with a pose, against the truth over the same volumes
    tracked, truth17 = np.array(s["eigenvalues_mm2"]), np.array(s["eigenvalues_truth_at_found_mm2"])
    assert np.all(np.abs(tracked - truth17) <= s["eigenvalue_bound_mm2"] + 2e-3)
    assert s["pc1_rms_error_mm"] == pytest.approx(math.sqrt((tracked[1] + tracked[2]) * 16 / 17), rel=1e-3)
    data = json.loads((tmp_path / "mitral_pca.json").read_text())
    assert data["n_lost"] == 3 and data["tracked_positions_mm"][9] is None
    assert (tmp_path / "fig4_3_mitral_pca.png").stat().st_size > 1000


def test_the_readmes_sentence_gives_what_the_command_gives(cli_run):
    """README ("The simulator in one paragraph"): the figures `echoguide experiment mitral-pca` prints (seed 0),
    to the digits the README quotes them."""
    from pathlib import Path

    _, s, _ = cli_run
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    text = " ".join(readme.split())
    tracked = ", ".join(f"{v:.2f}" for v in s["eigenvalues_mm2"])
    truth = ", ".join(f"{v:.2f}" for v in s["eigenvalues_truth_mm2"])
    assert f"eigenvalues of {tracked} mm^2 (seed 0), against {truth} mm^2" in text, (tracked, truth)
    assert f"its error is {s['tracking_rms_error_mm']:.2f} mm RMS" in text
    assert f"PC1 explains {100 * s['pc1_explained']:.0f} % of the variance" in text
    assert f"{s['pc1_rms_error_mm']:.2f} mm RMS ({s['pc1_max_error_mm']:.2f} mm at most)" in text
    assert np.max(np.abs(np.array(s["eigenvalues_mm2"]) - s["eigenvalues_truth_mm2"])) < 0.05  # "under 0.05 mm^2"
    ratio = np.array(s["eigenvalues_truth_mm2"]) / np.array([21.75, 5.49, 2.97])
    assert np.all((ratio > 1.06) & (ratio < 1.11)), ratio  # "7-10 % above the thesis' figures"
