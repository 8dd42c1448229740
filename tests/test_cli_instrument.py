"""``--instrument NAME|FILE`` on ``serve``, ``record``, ``demo`` and ``validate`` (issue 19, item 3): each
shipped example is accepted and reaches the trackers, a broken file is refused before any work with exit
status 2 and one line naming the file and the field."""

from __future__ import annotations

import functools
import json
import pickle
import shutil
from pathlib import Path

import pytest

from echoguide.cli import build_parser
from echoguide.instruments import SHIPPED, load_instrument
from echoguide.track import InstrumentModel
from cli_support import listing as _listing, run_main as _run

PHYSICS = Path(__file__).resolve().parents[1] / "validation" / "physics" / "volumes"

BROKEN = ("diameter_mm = 2.1\nlength_mm = 250\n[markers]\nband_width_mm = 1.2\nheight_mm = 0.8\n"
          "[[markers.rings]]\noffset_mm = 3\n[[markers.rings]]\noffset_mm = -3\n"
          "[markers.helix]\nstart_mm = 11\npitch_mm = 10\n")
BROKEN_MESSAGE = "markers.rings[1].offset_mm must be > markers.rings[0].offset_mm + band_width_mm = 4.2 (mm), got -3"


def _argv(command: str, tmp: Path) -> list[str]:
    """The shortest command line of each command (its other required arguments)."""
    return {"serve": ["serve"],
            "record": ["record", "--source", "igtl://127.0.0.1:18944", "--out", str(tmp / "r.seq.nrrd"), "--track"],
            "demo": ["demo", "--headless", "--quiet"],
            "validate": ["validate", str(tmp), "--out", str(tmp / "out")]}[command]


COMMANDS = ("serve", "record", "demo", "validate")


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("name", SHIPPED)
def test_each_command_accepts_each_shipped_example_by_name_and_as_a_file(command, name, tmp_path):
    expected = load_instrument(name)
    args = build_parser().parse_args([*_argv(command, tmp_path), "--instrument", name])
    assert args.instrument == expected
    path = tmp_path / f"copy of {name}.json"
    path.write_text(json.dumps(expected.to_dict()))
    args = build_parser().parse_args([*_argv(command, tmp_path), "--instrument", str(path)])
    assert args.instrument == expected


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_refuses_a_broken_file_with_one_line(command, tmp_path, capsys):
    bad = tmp_path / "my tool.toml"
    bad.write_text(BROKEN)
    before = _listing(tmp_path)
    rc, out, err = _run([*_argv(command, tmp_path), "--instrument", str(bad)], capsys)
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and out == "", err
    assert lines[0] == (f"echoguide {command}: error: --instrument {bad}: {BROKEN_MESSAGE} "
                        f"(see echoguide {command} --help)")
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_refuses_an_unknown_name_with_one_line(command, tmp_path, capsys):
    rc, out, err = _run([*_argv(command, tmp_path), "--instrument", "anchor"], capsys)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1, err
    assert ("--instrument must be anchor-driver, servo-anchor-driver, rod-5mm or a FILE.toml / FILE.json, "
            "got anchor") in err


def test_defaults():
    parse = build_parser().parse_args
    assert parse(["serve"]).instrument == load_instrument("anchor-driver")
    assert parse(["demo"]).instrument is None  # the scene's own
    assert parse(["validate", "."]).instrument is None  # each volume's label
    assert parse(["record", "--source", "igtl://h:1", "--out", "x.seq.nrrd"]).instrument is None


def test_record_refuses_an_instrument_without_track(tmp_path, capsys):
    argv = ["record", "--source", "igtl://127.0.0.1:1", "--out", str(tmp_path / "r.seq.nrrd"), "--instrument",
            "rod-5mm"]
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "--instrument: only with --track" in err
    assert _listing(tmp_path) == []


def test_demo_refuses_an_instrument_the_simulator_cannot_draw(tmp_path, capsys):
    thin = tmp_path / "guidewire.toml"
    thin.write_text('name = "guidewire"\ndiameter_mm = 0.8\nlength_mm = 300\n')
    rc, out, err = _run(["demo", "--headless", "--quiet", "--instrument", str(thin)], capsys)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.strip() == ("echoguide demo: error: --instrument guidewire: the simulator cannot draw it (diameter_mm must be "
                           "in [1, 12], got 0.8)")


# ------------------------------------------------------------------------------------------------------------
# the option reaches the trackers (the work itself stubbed where it would take long)
# ------------------------------------------------------------------------------------------------------------

def test_serve_tracks_the_given_instrument(monkeypatch, capsys):
    import echoguide.stream.serve as serve

    servers = []

    class Recorded(serve.TrackingServer):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            servers.append(self)

    monkeypatch.setattr(serve, "TrackingServer", Recorded)
    rc, out, err = _run(["serve", "--port", "0", "--seconds", "0.1", "--instrument", "rod-5mm", "--quiet", "--json"],
                        capsys)
    assert rc == 0, err
    itrack, _ = servers[0].tracker_factory()  # what each connection tracks with
    assert itrack.model == InstrumentModel.from_instrument(load_instrument("rod-5mm"))
    assert itrack.model.markers is None and itrack.model.diameter_mm == 5.0


def test_serve_defaults_to_the_shipped_anchor_driver():
    from echoguide.stream.serve import TrackingServer

    server = TrackingServer(port=0)
    try:
        itrack, _ = server.tracker_factory()
        assert itrack.model == InstrumentModel.from_instrument(load_instrument("anchor-driver"))
    finally:
        server.close()
    with pytest.raises(ValueError, match="not both"):
        TrackingServer(port=0, tracker_factory=lambda: None, instrument=load_instrument("rod-5mm"))


def test_record_tracks_the_given_instrument_and_says_so_in_the_sidecar(monkeypatch, tmp_path, capsys):
    import numpy as np

    import echoguide.stream.sources as sources
    from echoguide import io
    from echoguide.track.instrument import InstrumentPose
    from echoguide.track.target import TargetPose
    from echoguide.volume import Volume

    models = []

    class FakeTracker:
        def __init__(self, model):
            models.append(model)

        def update(self, volume):
            return InstrumentPose("lost", volume.timestamp_s)

    class FakeTarget:
        def update(self, volume, exclude=None):
            return TargetPose("lost", volume.timestamp_s)

    class Item:
        def __init__(self, n):
            self.volume = Volume(np.full((8, 8, 8), 10 + n, np.uint8), np.diag([0.5, 0.5, 0.5, 1.0]), 0.04 * n)

    class FakeSource:
        def __iter__(self):
            return iter([Item(0), Item(1)])

        def close(self):
            pass

    import echoguide.track as track
    monkeypatch.setattr(track, "InstrumentTracker", FakeTracker)
    monkeypatch.setattr(track, "TargetTracker", FakeTarget)
    monkeypatch.setattr(sources, "open_source", lambda spec, **kw: FakeSource())
    out = tmp_path / "r.seq.nrrd"
    rc, _, err = _run(["record", "--source", "igtl://127.0.0.1:1", "--out", str(out), "--track", "--quiet",
                       "--instrument", "servo-anchor-driver"], capsys)
    assert rc == 0, err
    desc = load_instrument("servo-anchor-driver")
    assert models == [InstrumentModel.from_instrument(desc)]
    sidecar = json.loads(Path(io.sidecar_path(out)).read_text())
    assert sidecar["metadata"]["instrument"] == desc.to_dict()


def _physics_folder(tmp_path: Path, names) -> Path:
    folder = tmp_path / "volumes"
    folder.mkdir()
    for name in names:
        for ext in (".nrrd", ".json"):
            shutil.copy(PHYSICS / f"{name}{ext}", folder / f"{name}{ext}")
    return folder


@pytest.mark.parametrize("given", [None, "rod-5mm"])
def test_validate_tracks_every_volume_with_the_given_instrument(given, monkeypatch, tmp_path, capsys):
    import importlib

    # the module (the package exports a function of the same name)
    ev = importlib.import_module("echoguide.validation.evaluate")
    from echoguide.track.instrument import InstrumentPose
    from echoguide.track.target import TargetPose

    models = []

    class FakeTracker:
        def __init__(self, model):
            models.append(model)

        def detect(self, volume):
            return InstrumentPose("lost", volume.timestamp_s)

    class FakeTarget:
        def detect(self, volume, exclude=None):
            return TargetPose("lost", volume.timestamp_s)

    monkeypatch.setattr(ev, "InstrumentTracker", FakeTracker)
    monkeypatch.setattr(ev, "TargetTracker", FakeTarget)
    folder = _physics_folder(tmp_path, ["anchor_A_phi00_roll000", sorted(PHYSICS.glob("empty_*.json"))[0].stem])
    out = tmp_path / "out"
    argv = ["validate", str(folder), "--out", str(out), "--no-ransac", "--no-montages", "--json", "--quiet"]
    rc, stdout, err = _run(argv + (["--instrument", given] if given else []), capsys)
    assert rc == 0, err
    doc = json.loads((out / "validate.json").read_text())
    if given is None:  # the anchor volume with its label's model, the empty one with every model of the set
        anchor = InstrumentModel.from_instrument(load_instrument("anchor-driver"))
        assert models == [anchor, anchor] and doc["instrument"] is None
    else:
        rod = InstrumentModel.from_instrument(load_instrument(given))
        assert models == [rod, rod]
        assert doc["instrument"] == load_instrument(given).to_dict()


def test_demo_gives_the_instrument_to_the_loop(monkeypatch, capsys):
    import echoguide.demo as demo

    seen = {}

    def fake_build_demo(**kw):
        seen.update(kw)
        raise ValueError("stopped before the loop (test)")

    monkeypatch.setattr(demo, "build_demo", fake_build_demo)
    monkeypatch.setattr(demo, "kernels_cached", lambda: True)
    rc, _, err = _run(["demo", "--headless", "--quiet", "--scene", "servo-tank", "--instrument", "anchor-driver"],
                      capsys)
    assert rc == 2 and "stopped before the loop (test)" in err
    assert seen["instrument"] == load_instrument("anchor-driver") and seen["scene"] == "servo-tank"


def test_the_demos_simulator_draws_the_instrument_in_the_scenes_materials():
    from echoguide.demo import _rig_drawing
    from echoguide.pipeline import servo_tank_rig
    from echoguide.sim import Instrument

    desc = load_instrument("anchor-driver")
    factory = functools.partial(_rig_drawing, functools.partial(servo_tank_rig, bpm=60.0, seed=0), desc)
    factory = pickle.loads(pickle.dumps(factory))  # the scanner process builds its rig from it
    rig = factory()
    own = servo_tank_rig(bpm=60.0, seed=0).scene.instrument  # the servo anchor driver, in heat-shrink
    assert own == Instrument.servo_anchor_driver()
    assert rig.scene.instrument == Instrument(diameter_mm=2.1, material=own.material, length_mm=250.0,
                                              markers=desc.markers, marker_material=own.marker_material)
    assert rig.scene.frame_at(0.0).instrument == rig.scene.instrument  # what each volume is rendered with
