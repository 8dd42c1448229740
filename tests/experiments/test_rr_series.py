"""Recorded RR series as the heart's rhythm (experiment servo --rr-file): reading, validation, layout."""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.cli import main
from echoguide.experiments.rr_series import load_rr_ms, mean_bpm, rhythm_from_rr


def test_text_and_npy_series_read_alike(tmp_path):
    rr = np.array([800.0, 820, 790, 1200, 560, 805])
    (tmp_path / "rr.txt").write_text("# RR (ms)\n" + "\n".join(f"{v:g}" for v in rr) + "\n\n")
    np.save(tmp_path / "rr.npy", rr.astype(np.int64))
    np.testing.assert_array_equal(load_rr_ms(tmp_path / "rr.txt"), rr)
    np.testing.assert_array_equal(load_rr_ms(tmp_path / "rr.npy"), rr)


@pytest.mark.parametrize("text, why", [("800\n0.8\n", "outside"), ("800\nabc\n", "not a number"), ("800\n", "at least 2")])
def test_bad_series_are_refused_with_a_reason(tmp_path, text, why):
    (tmp_path / "rr.txt").write_text(text)
    with pytest.raises(ValueError, match=why):
        load_rr_ms(tmp_path / "rr.txt")


def test_rhythm_lays_the_intervals_out_from_one_interval_before_zero():
    rr = [1000.0, 800.0, 900.0, 700.0, 1100.0]
    rh = rhythm_from_rr(rr, 1.5)
    np.testing.assert_allclose(rh.r_peaks_s, [-1.0, 0.0, 0.9, 1.6, 2.7])
    assert not np.any(rh.premature)
    np.testing.assert_allclose(np.diff(rh.r_peaks_s)[1:], np.array(rr[2:]) / 1000.0)
    assert mean_bpm(rh, 0.0, 2.0) == pytest.approx(60.0 * 2 / 1.6)
    with pytest.raises(ValueError, match="shorter"):
        rhythm_from_rr(rr, 10.0)


def test_cli_rr_file_errors_are_one_line_rc_2(tmp_path, capsys):
    (tmp_path / "rr.txt").write_text("800\n5\n")
    assert main(["experiment", "servo", "--scene", "heart", "--rr-file", str(tmp_path / "rr.txt"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "outside" in capsys.readouterr().err
    (tmp_path / "ok.txt").write_text("800\n810\n")
    assert main(["experiment", "servo", "--rr-file", str(tmp_path / "ok.txt"), "--out", str(tmp_path / "o")]) == 2
    assert "--scene heart" in capsys.readouterr().err
