"""Instrument description files (issue 19, item 3): the shipped examples are the built-in instruments, and
every malformed field is refused with one line that names the file and the field."""

from __future__ import annotations

import copy
import json
import pickle
from pathlib import Path

import pytest

from echoguide.instruments import (FORMAT, MAX_FILE_BYTES, SHIPPED, InstrumentDescription, InstrumentFileError,
                                   instrument_from_dict, load_instrument)
from echoguide.markers import MarkerLayout
from echoguide.sim import Instrument
from echoguide.track import InstrumentModel
from echoguide.validation.labels import parse_labels

PHYSICS = Path(__file__).resolve().parents[1] / "validation" / "physics" / "volumes"


# ------------------------------------------------------------------------------------------------------------
# the shipped examples
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, builtin", [("anchor-driver", Instrument.anchor_driver),
                                           ("servo-anchor-driver", Instrument.servo_anchor_driver)])
def test_a_shipped_anchor_driver_is_the_simulators_built_in_one(name, builtin):
    desc = load_instrument(name)
    inst = builtin()
    assert desc.name == name
    assert (desc.diameter_mm, desc.length_mm, desc.markers) == (inst.diameter_mm, inst.length_mm, inst.markers)
    assert InstrumentModel.from_instrument(desc) == InstrumentModel.from_instrument(inst)
    # the simulator draws it as its own, given the materials (a simulator concept the file does not hold)
    assert Instrument.from_description(desc, material=inst.material, marker_material=inst.marker_material) == inst


def test_the_shipped_rod_is_the_physics_sets_rod():
    desc = load_instrument("rod-5mm")
    labels = sorted(PHYSICS.glob("rod_*.json"))
    assert labels, PHYSICS
    for path in labels:
        lab, _, _ = parse_labels(json.loads(path.read_text()), str(path))
        assert (desc.diameter_mm, desc.markers) == (lab.diameter_mm, lab.markers) == (5.0, None), path.name
        assert InstrumentModel.from_instrument(desc) == InstrumentModel(diameter_mm=lab.diameter_mm,
                                                                        markers=lab.markers)
    assert desc.length_mm == 120.0  # validation/physics/generate.py's rod


def test_the_shipped_files_are_package_data_listed_in_pyproject():
    root = Path(__file__).resolve().parents[1]
    text = (root / "pyproject.toml").read_text()
    assert '"data/instruments/*.toml"' in text
    shipped = sorted(p.stem for p in (root / "src" / "echoguide" / "data" / "instruments").glob("*.toml"))
    assert shipped == sorted(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_description_survives_json_and_is_picklable(name, tmp_path):
    desc = load_instrument(name)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(desc.to_dict()))
    assert load_instrument(path) == desc
    assert load_instrument(str(path)) == desc
    assert pickle.loads(pickle.dumps(desc)) == desc


def test_the_name_defaults_to_the_files(tmp_path):
    path = tmp_path / "my-tool.TOML"
    path.write_text("diameter_mm = 3\nlength_mm = 200\n")
    desc = load_instrument(path)
    assert desc == InstrumentDescription("my-tool", 3.0, 200.0, None, "")
    assert isinstance(desc.diameter_mm, float)


def test_the_schemas_toml_example_in_the_docstring_loads(tmp_path):
    """The module docstring's (and so the README's) example is a valid file: the anchor driver."""
    import echoguide.instruments as mod

    doc = mod.__doc__
    block = doc[doc.index('    format = "echoguide-instrument/1"'):doc.index("\n\nIn JSON")]
    text = "\n".join(line[4:] for line in block.splitlines())
    path = tmp_path / "example.toml"
    path.write_text(text)
    desc = load_instrument(path)
    shipped = load_instrument("anchor-driver")
    assert (desc.diameter_mm, desc.length_mm, desc.markers) == (shipped.diameter_mm, shipped.length_mm,
                                                                shipped.markers)


def test_the_readmes_example_file_loads(tmp_path):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert FORMAT in readme and "--instrument" in readme
    text = readme[readme.index("```toml\n") + len("```toml\n"):]
    text = text[: text.index("```")]
    path = tmp_path / "readme.toml"
    path.write_text(text)
    desc = load_instrument(path)
    assert desc.name == "my-driver" and desc.markers == MarkerLayout() and desc.diameter_mm == 2.1


# ------------------------------------------------------------------------------------------------------------
# malformed files: one line, the file and the field
# ------------------------------------------------------------------------------------------------------------

def _anchor() -> dict:
    return load_instrument("anchor-driver").to_dict()


def _set(path: str, value):
    """A mutation of the anchor driver's document: ``path`` like ``markers.rings.1.offset_mm``; value
    ``DELETE`` removes the key."""
    def apply(doc):
        keys = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = doc
        for k in keys[:-1]:
            node = node[k]
        if value is DELETE:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value
        return doc
    return apply


DELETE = object()

BAD_FIELDS = [
    (_set("diameter_mm", 0.2), "diameter_mm must be in [0.5, 15] (mm), got 0.2"),
    (_set("diameter_mm", 40), "diameter_mm must be in [0.5, 15] (mm), got 40"),
    (_set("diameter_mm", "2.1"), "diameter_mm must be a number (mm), got a string ('2.1')"),
    (_set("diameter_mm", True), "diameter_mm must be a number (mm), got a boolean (true)"),
    (_set("diameter_mm", None), "diameter_mm must be a number (mm), got null"),
    (_set("diameter_mm", DELETE), "diameter_mm is missing"),
    (_set("length_mm", 10), "length_mm must be in [20, 2000] (mm), got 10"),
    (_set("length_mm", 21.0),
     "length_mm must be > the helix's end, markers.helix.start_mm + pitch_mm + band_width_mm / 2 = 21.6 (mm), "
     "got 21"),
    (_set("length_mm", [250]), "length_mm must be a number (mm), got a list of 1"),
    (_set("length_mm", DELETE), "length_mm is missing"),
    (_set("format", "echoguide-instrument/2"),
     "format must be 'echoguide-instrument/1', got 'echoguide-instrument/2'"),
    (_set("format", 1), "format must be a string, got 1"),
    (_set("name", ""), "name must be 1-64 printable characters, got ''"),
    (_set("name", "a\nb"), "name must be 1-64 printable characters, got 'a\\nb'"),
    (_set("description", 3), "description must be a string, got 3"),
    (_set("diamter_mm", 2.1), "unknown key diamter_mm (allowed: diameter_mm, length_mm, format, name, "
                              "description, markers)"),
    (_set("markers", "foam"), "markers must be a table (a JSON object), got a string ('foam')"),
    (_set("markers.material", "foam"),
     "unknown key markers.material (allowed in markers: band_width_mm, height_mm, rings, helix)"),
    (_set("markers.band_width_mm", 0), "markers.band_width_mm must be > 0 (mm), got 0"),
    (_set("markers.band_width_mm", 6.0),
     "markers.rings[1].offset_mm must be > markers.rings[0].offset_mm + band_width_mm = 9 (mm), got 8"),
    (_set("markers.height_mm", -1), "markers.height_mm must be in [0, 5] (mm), got -1"),
    (_set("markers.height_mm", DELETE), "markers.height_mm is missing"),
    (_set("markers.rings", {"offset_mm": 3}), "markers.rings must be a list of 2 rings, got a table"),
    (_set("markers.rings", [{"offset_mm": 3}]),
     "markers.rings must list exactly 2 rings (the tracker identifies two rings and the helix), got 1"),
    (_set("markers.rings", [{"offset_mm": 3}, {"offset_mm": 8}, {"offset_mm": 13}]),
     "markers.rings must list exactly 2 rings (the tracker identifies two rings and the helix), got 3"),
    (_set("markers.rings.0", 3.0), "markers.rings[0] must be a table (a JSON object), got 3"),
    (_set("markers.rings.0.offset_mm", -3), "markers.rings[0].offset_mm must be >= 0 (mm), got -3"),
    (_set("markers.rings.1.offset_mm", -3),
     "markers.rings[1].offset_mm must be > markers.rings[0].offset_mm + band_width_mm = 4.2 (mm), got -3"),
    (_set("markers.rings.1.offset_mm", 4.0),
     "markers.rings[1].offset_mm must be > markers.rings[0].offset_mm + band_width_mm = 4.2 (mm), got 4"),
    (_set("markers.rings.1.width_mm", 1.0),
     "unknown key markers.rings[1].width_mm (allowed in markers.rings[1]: offset_mm)"),
    (_set("markers.rings.1.offset_mm", DELETE), "markers.rings[1].offset_mm is missing"),
    (_set("markers.helix.start_mm", 9.0),
     "markers.helix.start_mm must be > markers.rings[1].offset_mm + band_width_mm = 9.2 (mm), got 9"),
    (_set("markers.helix.pitch_mm", 0), "markers.helix.pitch_mm must be > 0 (mm), got 0"),
    (_set("markers.helix.turns", 2), "unknown key markers.helix.turns (allowed in markers.helix: start_mm, "
                                     "pitch_mm)"),
    (_set("markers.helix", DELETE), "markers.helix is missing"),
    (_set("markers.helix", [10, 8]), "markers.helix must be a table (a JSON object), got a list of 2"),
]


@pytest.mark.parametrize("mutate, message", BAD_FIELDS, ids=[m for _, m in BAD_FIELDS])
def test_each_malformed_field_is_named_in_one_line(mutate, message, tmp_path):
    path = tmp_path / "tool.json"
    path.write_text(json.dumps(mutate(_anchor())))
    with pytest.raises(InstrumentFileError) as exc:
        load_instrument(path)
    assert str(exc.value) == f"{path}: {message}"
    # the pure checker says the same for the parsed document
    with pytest.raises(InstrumentFileError) as exc:
        instrument_from_dict(mutate(_anchor()), where="tool.json")
    assert str(exc.value) == f"tool.json: {message}"


def test_the_mutations_start_from_a_valid_document():
    doc = _anchor()
    assert instrument_from_dict(copy.deepcopy(doc), where="x").markers == MarkerLayout()
    doc["markers"] = None  # JSON null: a plain shaft
    assert instrument_from_dict(doc, where="x").markers is None


BAD_FILES = [  # (file name, content (str or bytes), message after "PATH: ")
    ("tool.toml", "diameter_mm = 2.1\nlength_mm = 250\n[markers]\nband_width_mm = 1.2\nheight_mm = 0.8\n"
                  "[[markers.rings]]\noffset_mm = 3\n[[markers.rings]]\noffset_mm = -3\n"
                  "[markers.helix]\nstart_mm = 11\npitch_mm = 10\n",
     "markers.rings[1].offset_mm must be > markers.rings[0].offset_mm + band_width_mm = 4.2 (mm), got -3"),
    ("tool.toml", "diameter_mm = nan\nlength_mm = 250\n", "diameter_mm must be a finite number (mm), got nan"),
    ("tool.toml", "diameter_mm = inf\nlength_mm = 250\n", "diameter_mm must be a finite number (mm), got inf"),
    ("tool.toml", "diameter_mm = 2\nlength_mm = " + "9" * 400 + "\n",
     "length_mm must be a finite number (mm), got a very large integer"),
    ("tool.toml", "diameter_mm = 2.1\nlength_mm = 250\nlength_mm = 260\n", "not valid TOML ("),
    ("tool.toml", "diameter_mm = 2.1\nlength_mm = \n", "not valid TOML ("),
    ("tool.toml", b"diameter_mm = 2.1 # \xff\n", "not UTF-8 text"),
    ("tool.json", '{"diameter_mm": 2.1, "length_mm": 250,}', "not valid JSON (Expecting property name enclosed "
                                                             "in double quotes at line 1 column 39)"),
    ("tool.json", '{"diameter_mm": NaN, "length_mm": 250}', "diameter_mm must be a finite number (mm), got nan"),
    ("tool.json", '{"diameter_mm": 2.1, "length_mm": 250, "length_mm": 20}', "key length_mm given twice"),
    ("tool.json", '[2.1, 250]', "must be a table (a JSON object), got a list of 2"),
    ("tool.json", "[" * 100_000 + "]" * 100_000, "200000 bytes, too large for an instrument description (at most "
                                                 "65536)"),
    ("tool.json", "[" * 30_000 + "]" * 30_000, "nested too deeply"),
]


@pytest.mark.parametrize("name, content, message", BAD_FILES, ids=[m[:40] for _, _, m in BAD_FILES])
def test_a_malformed_file_is_one_line(name, content, message, tmp_path):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    with pytest.raises(InstrumentFileError) as exc:
        load_instrument(path)
    text = str(exc.value)
    assert text.startswith(f"{path}: {message}"), text
    assert "\n" not in text


def test_a_missing_or_unreadable_or_odd_source_is_one_line(tmp_path):
    cases = {
        str(tmp_path / "none.toml"): "no such file",
        str(tmp_path): None,  # a folder without a suffix: not a shipped name
        "anchor_driver": "not a shipped instrument (anchor-driver, servo-anchor-driver, rod-5mm) nor a FILE.toml "
                         "or FILE.json",
        str(tmp_path / "tool.yaml"): "not a shipped instrument",
    }
    (tmp_path / "dir.toml").mkdir()
    cases[str(tmp_path / "dir.toml")] = "not a file"
    for source, message in cases.items():
        with pytest.raises(InstrumentFileError) as exc:
            load_instrument(source)
        assert str(exc.value).startswith(f"{source}: {message or 'not a shipped instrument'}"), str(exc.value)


def test_a_file_is_read_only_up_to_the_limit(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text("# " + "x" * MAX_FILE_BYTES + "\ndiameter_mm = 2.1\nlength_mm = 250\n")
    with pytest.raises(InstrumentFileError, match=r"bytes, too large for an instrument description \(at most 65536\)"):
        load_instrument(path)
