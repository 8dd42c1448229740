"""Labelled folders (format echoguide-labels/1): parsing, malformed sidecars, recordings, and `echoguide validate`."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from echoguide import io
from echoguide.cli import main
from echoguide.markers import MarkerLayout
from echoguide.validation.labels import (LABEL_FORMAT, InstrumentLabel, LabelError, LabelledVolume, TargetLabel,
                                         load_labelled_folder, parse_labels)
from echoguide.volume import FieldOfView, Volume

MARKERS = {"ring_offsets_mm": [3, 8], "helix_start_mm": 11, "helix_pitch_mm": 10, "band_width_mm": 1.2,
           "height_mm": 0.8}

LABEL = {
    "format": LABEL_FORMAT,
    "instrument": {"diameter_mm": 2.1, "tip_mm": [1.0, -2.0, 30.0], "direction": [-0.6, 0.0, -0.8],
                   "roll_rad": 0.5, "markers": MARKERS},
    "target": {"position_mm": [0.0, 1.0, 40.0], "normal": [0.0, 0.0, -1.0]},
    "field_of_view": {"kind": "sector", "apex_mm": [0.0, 0.0, 0.0], "half_angles_deg": [30.0, 15.0]},
    "notes": "kept, not read",
}


def _volume(seed=0, shape=(12, 10, 8), high=6):
    vox = np.random.default_rng(seed).integers(0, high, shape, dtype=np.uint8)
    return Volume.from_spacing(vox, (0.5, 0.5, 0.5))


def _write(folder, name, label, *, seed=0, raw_text=None):
    folder.mkdir(parents=True, exist_ok=True)
    io.write_volume(folder / f"{name}.nrrd", _volume(seed))
    side = folder / f"{name}.json"
    side.write_text(raw_text if raw_text is not None else json.dumps(label), encoding="utf-8")
    return side


def _label(**changes):
    obj = copy.deepcopy(LABEL)
    for key, value in changes.items():
        if "." in key:
            outer, inner = key.split(".")
            if value is _DELETE:
                del obj[outer][inner]
            else:
                obj[outer][inner] = value
        elif value is _DELETE:
            del obj[key]
        else:
            obj[key] = value
    return obj


_DELETE = object()


# ----------------------------------------------------------------------------------------------
# A good folder
# ----------------------------------------------------------------------------------------------

def test_load_a_labelled_folder(tmp_path):
    folder = tmp_path / "set"
    _write(folder, "b_full", LABEL, seed=1)
    _write(folder, "a_empty", {"format": LABEL_FORMAT, "instrument": None, "target": None}, seed=2)
    _write(folder, "c_linear", _label(field_of_view={"kind": "linear"}, target=None), seed=3)
    _write(folder, "d_sector_box", _label(field_of_view={"kind": "sector", "half_angles_deg": None}), seed=4)
    (folder / "README.txt").write_text("not a volume")  # other files are ignored
    got = load_labelled_folder(folder)
    assert [lv.name for lv in got] == ["a_empty", "b_full", "c_linear", "d_sector_box"]  # sorted by file name
    assert all(isinstance(lv, LabelledVolume) for lv in got)
    empty, full, linear, sector_box = got

    # the volume is the one written
    np.testing.assert_array_equal(full.volume.voxels, _volume(1).voxels)
    np.testing.assert_allclose(full.volume.us_from_ijk, _volume(1).us_from_ijk)

    inst = full.instrument
    assert isinstance(inst, InstrumentLabel)
    assert inst.diameter_mm == 2.1 and inst.roll_rad == 0.5
    np.testing.assert_array_equal(inst.tip_mm, [1.0, -2.0, 30.0])
    np.testing.assert_allclose(inst.direction, [-0.6, 0.0, -0.8], atol=1e-12)
    assert abs(np.linalg.norm(inst.direction) - 1.0) < 1e-12
    assert inst.markers == MarkerLayout(ring_offsets_mm=(3.0, 8.0), helix_start_mm=11.0, helix_pitch_mm=10.0,
                                        band_width_mm=1.2, height_mm=0.8)
    assert isinstance(full.target, TargetLabel)
    np.testing.assert_array_equal(full.target.position_mm, [0.0, 1.0, 40.0])
    np.testing.assert_array_equal(full.target.normal, [0.0, 0.0, -1.0])
    assert full.field_of_view == FieldOfView("sector", (0.0, 0.0, 0.0), (30.0, 15.0))
    assert full.geometry == "pyramidal"
    assert full.extra["notes"] == "kept, not read"

    assert empty.instrument is None and empty.target is None and empty.field_of_view is None
    assert empty.geometry == "box"
    assert linear.field_of_view == FieldOfView("linear") and linear.geometry == "box" and linear.target is None
    assert sector_box.field_of_view == FieldOfView("sector") and sector_box.geometry == "box"


def test_a_slightly_off_unit_direction_is_normalised_and_optional_fields_may_be_absent():
    obj = _label(**{"instrument.direction": [0.0, 0.0005, -1.0003], "instrument.roll_rad": _DELETE,
                    "instrument.markers": None, "target.normal": None})
    inst, tgt, fov = parse_labels(obj, "x.json")
    assert abs(np.linalg.norm(inst.direction) - 1.0) < 1e-12
    assert inst.roll_rad is None and inst.markers is None and tgt.normal is None
    assert not inst.tip_mm.flags.writeable and not inst.direction.flags.writeable
    # a label without "format" is taken as the current format
    assert parse_labels(_label(format=_DELETE), "x.json")[0] is not None


def test_a_recording_yields_one_labelled_volume_per_frame(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    vols = [_volume(s).with_voxels(_volume(s).voxels, timestamp_s=0.04 * s, frame_index=s) for s in range(2)]
    second = _label(instrument=None)
    io.write_sequence(folder / "run.seq.nrrd", vols, frames=[LABEL, second])
    got = load_labelled_folder(folder)
    assert [lv.name for lv in got] == ["run[0]", "run[1]"]
    np.testing.assert_array_equal(got[0].volume.voxels, vols[0].voxels)
    np.testing.assert_array_equal(got[1].volume.voxels, vols[1].voxels)
    assert got[0].instrument is not None and got[1].instrument is None
    assert got[0].field_of_view == FieldOfView("sector", (0.0, 0.0, 0.0), (30.0, 15.0))
    assert got[1].extra["notes"] == "kept, not read"


def test_a_recording_with_identical_frames(tmp_path):
    folder = tmp_path / "rec2"
    folder.mkdir()
    vols = [_volume(0).with_voxels(_volume(0).voxels, timestamp_s=float(s), frame_index=s) for s in range(2)]
    io.write_sequence(folder / "NAME.seq.nrrd", vols, frames=[LABEL, LABEL])
    got = load_labelled_folder(folder)
    assert [lv.name for lv in got] == ["NAME[0]", "NAME[1]"]
    for lv in got:
        np.testing.assert_array_equal(lv.instrument.tip_mm, [1.0, -2.0, 30.0])


def test_a_recording_without_label_frames_is_refused(tmp_path):
    folder = tmp_path / "rec3"
    folder.mkdir()
    vols = [_volume(0).with_voxels(_volume(0).voxels, timestamp_s=float(s), frame_index=s) for s in range(2)]
    io.write_sequence(folder / "NAME.seq.nrrd", vols)
    with pytest.raises(LabelError, match=r"NAME\.seq\.json"):
        load_labelled_folder(folder)


def test_a_bad_frame_of_a_recording_is_named(tmp_path):
    folder = tmp_path / "rec4"
    folder.mkdir()
    vols = [_volume(0).with_voxels(_volume(0).voxels, timestamp_s=float(s), frame_index=s) for s in range(2)]
    io.write_sequence(folder / "NAME.seq.nrrd", vols, frames=[LABEL, _label(target=_DELETE)])
    with pytest.raises(LabelError, match=r"NAME\.seq\.json frame 1.*'target'"):
        load_labelled_folder(folder)


# ----------------------------------------------------------------------------------------------
# Malformed sidecars
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("label,key", [
    (_label(instrument=_DELETE), "'instrument'"),
    (_label(target=_DELETE), "'target'"),
    (_label(**{"instrument.direction": [0.0, 0.0, -2.0]}), "'direction'"),
    (_label(**{"instrument.direction": [0.0, 0.0, 0.0]}), "'direction'"),
    (_label(**{"instrument.tip_mm": [1.0, 2.0]}), "'tip_mm'"),
    (_label(**{"instrument.tip_mm": [1.0, "a", 3.0]}), "'tip_mm'"),
    (_label(**{"instrument.tip_mm": _DELETE}), "'tip_mm'"),
    (_label(**{"instrument.diameter_mm": -1.0}), "'diameter_mm'"),
    (_label(**{"instrument.diameter_mm": True}), "'diameter_mm'"),
    (_label(**{"instrument.markers": dict(MARKERS, colour="red")}), "colour"),
    (_label(**{"instrument.markers": dict(MARKERS, ring_offsets_mm=[8, 3])}), "markers"),
    (_label(**{"target.position_mm": [0.0, 1.0]}), "'position_mm'"),
    (_label(**{"target.normal": [0.0, 0.5, 0.0]}), "'normal'"),
    (_label(format="echoguide-labels/2"), "format"),
    (_label(field_of_view={"kind": "curved"}), "field_of_view"),
    (_label(field_of_view={"kind": "sector", "half_angles_deg": [95.0, 10.0]}), "field_of_view"),
    (_label(instrument=[1, 2, 3]), "'instrument'"),
    ([LABEL], "JSON object"),
], ids=["no-instrument-key", "no-target-key", "non-unit-direction", "zero-direction", "tip-2-numbers",
        "tip-not-numbers", "no-tip", "negative-diameter", "bool-diameter", "unknown-marker-key",
        "bad-marker-offsets", "target-2-numbers", "non-unit-normal", "wrong-format", "bad-fov-kind",
        "bad-fov-angles", "instrument-not-object", "not-an-object"])
def test_malformed_sidecars_name_the_file_and_the_key(tmp_path, label, key):
    side = _write(tmp_path / "bad", "vol", label)
    with pytest.raises(LabelError) as exc:
        load_labelled_folder(tmp_path / "bad")
    msg = str(exc.value)
    assert str(side) in msg, msg
    assert key in msg, msg


def test_invalid_json_is_named(tmp_path):
    side = _write(tmp_path / "bad", "vol", None, raw_text='{"format": "echoguide-labels/1", "instrument": nul')
    with pytest.raises(LabelError, match="not valid JSON") as exc:
        load_labelled_folder(tmp_path / "bad")
    assert str(side) in str(exc.value)


def test_a_volume_without_its_sidecar_is_refused(tmp_path):
    folder = tmp_path / "nosidecar"
    _write(folder, "good", LABEL)
    io.write_volume(folder / "orphan.nrrd", _volume(5))
    with pytest.raises(LabelError) as exc:
        load_labelled_folder(folder)
    msg = str(exc.value)
    assert str(folder / "orphan.json") in msg and "orphan.nrrd" in msg and "missing" in msg


def test_an_empty_folder_is_refused(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "labels.json").write_text(json.dumps(LABEL))  # a sidecar alone is no labelled volume
    with pytest.raises(LabelError, match="no labelled volumes") as exc:
        load_labelled_folder(folder)
    assert str(folder) in str(exc.value)


def test_a_path_that_is_not_a_folder_is_refused(tmp_path):
    side = _write(tmp_path / "f", "vol", LABEL)
    for path in (tmp_path / "missing", side, tmp_path / "f" / "vol.nrrd"):
        with pytest.raises(LabelError, match="not a folder") as exc:
            load_labelled_folder(path)
        assert str(path) in str(exc.value)


def test_label_error_is_a_value_error():
    assert issubclass(LabelError, ValueError)
    with pytest.raises(ValueError, match="where.json"):
        parse_labels({"format": LABEL_FORMAT, "target": None}, "where.json")


# ----------------------------------------------------------------------------------------------
# echoguide validate
# ----------------------------------------------------------------------------------------------

def test_validate_cli_reports_a_bad_sidecar(tmp_path, capsys):
    side = _write(tmp_path / "bad", "vol", _label(**{"instrument.tip_mm": [1.0, 2.0]}))
    rc = main(["validate", str(tmp_path / "bad"), "--out", str(tmp_path / "out"), "--quiet"])
    captured = capsys.readouterr()
    assert rc == 2
    assert "error" in captured.err and str(side) in captured.err and "'tip_mm'" in captured.err
    assert not (tmp_path / "out" / "validate.json").exists()


def test_validate_cli_on_a_tiny_folder(tmp_path, capsys):
    folder = tmp_path / "good"
    _write(folder, "noise", {"format": LABEL_FORMAT, "instrument": None, "target": None}, seed=6)
    out = tmp_path / "out"
    rc = main(["validate", str(folder), "--out", str(out), "--json", "--no-montages", "--no-ransac"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    lines = [ln for ln in captured.out.splitlines() if ln.strip()]
    assert len(lines) == 1, captured.out
    doc = json.loads(lines[0])
    assert doc["folder"] == str(folder) and doc["montages"] == []
    summary = doc["summary"]
    assert set(summary) == {"all", "box"}
    for part in summary.values():
        assert "false_poses" in part
        assert part["false_poses"] == 0  # low-level noise holds no instrument
        assert part["volumes"] == 1 and part["no_instrument_volumes"] == 1 and part["instrument_volumes"] == 0
    assert (out / "validate.md").is_file() and (out / "validate.md").read_text(encoding="utf-8").strip()
    saved = json.loads((out / "validate.json").read_text(encoding="utf-8"))
    assert saved["summary"] == summary
    assert [v["name"] for v in saved["volumes"]] == ["noise"]
    assert saved["volumes"][0]["instrument_found"] is False
