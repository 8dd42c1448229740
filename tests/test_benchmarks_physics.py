"""``bench track``'s ``physics_set``: located relative to the checkout, overridable, skipped without a set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import echoguide
from echoguide import io
from echoguide.benchmarks import PHYSICS_SET_ENV, _physics_set, physics_set_folder
from echoguide.volume import Volume

SUMMARY_KEYS = ("detected_fraction", "angle_rms_deg", "angle_max_deg", "axis_offset_max_mm", "tip_rms_mm",
                "false_poses", "target_rms_mm")


def test_default_folder_is_the_checkouts_validation_set(monkeypatch):
    monkeypatch.delenv(PHYSICS_SET_ENV, raising=False)
    expected = Path(echoguide.__file__).resolve().parents[2] / "validation" / "physics" / "volumes"
    assert physics_set_folder() == expected


def test_missing_folder_is_skipped_not_an_error(monkeypatch, tmp_path):
    monkeypatch.setenv(PHYSICS_SET_ENV, str(tmp_path / "absent"))
    out = _physics_set(quick=True)
    assert set(out) == {"folder", "skipped"} and PHYSICS_SET_ENV in out["skipped"]


def test_folder_without_labelled_volumes_is_skipped(monkeypatch, tmp_path):
    monkeypatch.setenv(PHYSICS_SET_ENV, str(tmp_path))
    out = _physics_set(quick=False)
    assert "skipped" in out and "no labelled volumes" in out["skipped"]


def _write_empty_volume(folder: Path, name: str, k: int) -> None:
    """A water-only volume (speckle-free noise floor) labelled as having no instrument and no target."""
    rng = np.random.default_rng(k)
    vox = rng.integers(0, 12, size=(40, 24, 32), dtype=np.uint8)
    io.write_volume(folder / f"{name}.nrrd", Volume(vox, np.diag([0.5, 0.5, 0.5, 1.0])))
    (folder / f"{name}.json").write_text(json.dumps({"format": "echoguide-labels/1", "instrument": None,
                                                     "target": None, "field_of_view": {"kind": "linear"}}))


def test_override_folder_is_evaluated_and_quick_takes_every_4th_volume(monkeypatch, tmp_path):
    pytest.importorskip("skimage")
    for k in range(5):
        _write_empty_volume(tmp_path, f"empty_{k}", k)
    monkeypatch.setenv(PHYSICS_SET_ENV, str(tmp_path))
    full = _physics_set(quick=False)
    quick = _physics_set(quick=True)
    assert full["folder"] == str(tmp_path) and full["volumes"] == 5 and "subset" not in full
    assert quick["volumes"] == 2 and quick["volumes_in_set"] == 5 and quick["subset"] == "every 4th volume"
    for out in (full, quick):
        for key in SUMMARY_KEYS + ("ransac", "by_field_of_view", "baseline_config"):
            assert key in out
        assert out["no_instrument_volumes"] == out["volumes"]
        assert out["detected_fraction"] is None  # no instrument volumes
        assert set(out["by_field_of_view"]) == {"box"}
    cfg = full["baseline_config"]
    assert cfg["function"] == "echoguide.track.ransac.ransac_line" and cfg["seed"] == 0
    assert cfg["arguments"]["seed"] == 0
    json.dumps(full)  # JSON-able
