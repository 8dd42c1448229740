"""The command line's contract with its user (issue 22): arguments checked before any work, in the user's
terms; no silent overwrite; help and defaults on every option; one set of scene names; Ctrl-C and SIGTERM
stop every command with one line and exit status 130 / 143; status lines while waiting for a sender."""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

import echoguide
from echoguide import _cli_args as A
from echoguide.cli import build_parser, main
from cli_support import listing as _listing, run_main as _run

SRC = str(Path(echoguide.__file__).resolve().parents[1])
WAIT_S = 600.0  # a bound on waits that end on a condition (first numba compile on a loaded machine)


# ------------------------------------------------------------------------------------------------------------
# bad arguments: exit status 2, one line in the user's terms, no traceback, nothing left behind
# ------------------------------------------------------------------------------------------------------------

BAD = [
    (["demo", "--imaging-delay-ms", "-5"], "--imaging-delay-ms must be >= 0 (ms), got -5"),
    (["demo", "--bpm", "0"], "--bpm must be in [20, 200] (per minute), got 0"),
    (["demo", "--port", "70000"], "--port must be an integer in [0, 65535], got 70000"),
    (["demo", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["demo", "--duration", "0"], "--duration must be > 0 (s), got 0"),
    (["demo", "--offline", "--seconds", "0", "--out", "{tmp}/o"], "--seconds must be in (0, 60] (s), got 0"),
    (["demo", "--offline", "--seconds", "-1", "--out", "{tmp}/o"], "--seconds must be in (0, 60] (s), got -1"),
    (["demo", "--source", "igtl://nohost"], "--source must name a port"),
    (["demo", "--headless", "--source", "http://x"], "--source must be igtl://HOST:PORT"),
    (["demo", "--scene", "moon"], "--scene must be one of beating-heart, servo-tank"),
    (["demo", "--headless", "--report", "{tmp}/file.txt/rep"], "--report must be a writable folder"),
    (["experiment", "servo", "--duration", "0", "--out", "{tmp}/o"], "--duration must be > 4 (s), got 0"),
    (["experiment", "servo", "--bpm", "60", "300", "--out", "{tmp}/o"], "--bpm must be in [20, 200] (per minute)"),
    (["experiment", "servo", "--predictor", "bogus", "--out", "{tmp}/o"],
     "--predictor must be one of none, fourier-ekf, ekg-fourier, all, got bogus"),
    (["experiment", "servo", "--premature", "0.9", "--out", "{tmp}/o"], "--premature must be in [0, 0.5] (fraction)"),
    (["experiment", "bode", "--stroke-mm", "5"], "unrecognized arguments: --stroke-mm"),  # servo's, not bode's
    (["experiment", "moon"], "NAME must be one of tank, servo, bode, mitral-pca, got moon"),
    (["render", "{tmp}/rec.seq.nrrd", "--overlays", "{tmp}/notes.txt", "--out", "{tmp}/o"],
     "--overlays must be a JSON file, got {tmp}/notes.txt (Expecting value at line 1 column 1)"),
    (["render", "{tmp}/rec.seq.nrrd", "--step", "0", "--out", "{tmp}/o"], "--step must be in (0, 64] (voxels), got 0"),
    (["render", "{tmp}/rec.seq.nrrd", "--width", "0", "--out", "{tmp}/o"], "--width must be an integer in [1, 8192]"),
    (["render", "{tmp}/missing.seq.nrrd", "--out", "{tmp}/o"], "FILE.seq.nrrd must be an existing file"),
    (["simulate", "--scene", "tank", "--frames", "0", "--out", "{tmp}/o/a.seq.nrrd"],
     "--frames must be an integer >= 1 (volumes), got 0"),
    (["simulate", "--scene", "tank", "--frames", "2", "--out", "{tmp}/a.nrrd"], "must be a file name ending in .seq.nrrd"),
    (["simulate", "--scene", "tank", "--frames", "2", "--out", "{tmp}/file.txt/a.seq.nrrd"],
     "--out must be in a writable folder"),
    (["simulate", "--scene", "heart", "--frames", "2", "--variability", "2", "--out", "{tmp}/a.seq.nrrd"],
     "--variability must be in [0, 1] (fraction), got 2"),
    (["validate", "{tmp}/nowhere"], "FOLDER must be an existing folder, got {tmp}/nowhere (not found)"),
    (["record", "--source", "igtl://127.0.0.1", "--out", "{tmp}/r.seq.nrrd"], "--source must name a port"),
    (["record", "--source", "igtl://127.0.0.1:0?listen", "--out", "{tmp}/r.nrrd"], "ending in .seq.nrrd"),
    (["record", "--source", "igtl://127.0.0.1:0?listen", "--frames", "0", "--out", "{tmp}/r.seq.nrrd"],
     "--frames must be an integer >= 1 (volumes), got 0"),
    (["serve", "--source", "ftp://x"], "--source must be igtl://HOST:PORT"),
    (["serve", "--max-clients", "0"], "--max-clients must be an integer >= 1, got 0"),
]


@pytest.mark.parametrize("argv, message", BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_a_bad_argument_is_one_line_in_the_users_terms_and_leaves_nothing(argv, message, tmp_path, capsys):
    (tmp_path / "rec.seq.nrrd").write_bytes(b"NRRD0004\n")  # exists: only its existence is checked first
    (tmp_path / "notes.txt").write_text("my notes, not JSON\n")
    (tmp_path / "file.txt").write_text("a file, not a folder\n")
    before = _listing(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc, out, err = _run(argv, capsys)
    assert rc == 2, (rc, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert message.replace("{tmp}", str(tmp_path)) in lines[0], lines[0]
    assert lines[0].startswith("echoguide ") and "Traceback" not in err and out == ""
    assert "_s " not in lines[0] and "duration_s" not in lines[0]  # no internal names
    assert _listing(tmp_path) == before  # no output folder or file created


def test_predictor_choices_are_listed_once(capsys):
    rc, _, err = _run(["experiment", "servo", "--predictor", "bogus"], capsys)
    assert rc == 2 and err.count("none") == 1


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else True,
                    reason="root writes into read-only folders; a POSIX permission test")
def test_a_read_only_report_folder_is_refused_at_the_start(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, out, err = _run(["demo", "--headless", "--duration", "3", "--report", str(ro / "rep")], capsys)
        assert rc == 2 and "--report must be a writable folder" in err and str(ro) in err
        rc, out, err = _run(["demo", "--headless", "--duration", "3", "--report", str(ro)], capsys)
        assert rc == 2 and "not writable" in err
    finally:
        ro.chmod(0o755)
    assert list(ro.iterdir()) == []  # the write probe is removed


def test_an_unwritable_report_folder_is_refused_at_the_start_even_as_root(tmp_path, capsys, monkeypatch):
    """Root writes into read-only folders, so the refusal is shown with the probe's open failing as on a
    read-only folder (or file system): one line, exit status 2, before the demo builds anything."""
    import echoguide.demo as demo

    real_open = os.open

    def read_only_open(path, flags, *args):
        if Path(path).name.startswith(".echoguide-write-test") and Path(path).parent == tmp_path:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(A.os, "open", read_only_open)
    monkeypatch.setattr(demo, "run_demo", lambda **kw: pytest.fail("the demo started"))
    rc, out, err = _run(["demo", "--headless", "--duration", "3", "--report", str(tmp_path / "rep")], capsys)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1
    assert f"--report must be a writable folder: {tmp_path} is not writable (Permission denied)" in err
    assert list(tmp_path.iterdir()) == []


def test_a_busy_viewer_port_is_refused_before_anything_starts(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, out, err = _run(["demo", "--port", str(port), "--duration", "1"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and out == ""
    assert f"--port {port} on 127.0.0.1 cannot be listened on" in err


def test_a_bad_argument_exits_2_from_the_shell(tmp_path):
    """The same through ``python -m echoguide.cli``: exit status 2, one line on stderr."""
    p = subprocess.run([sys.executable, "-m", "echoguide.cli", "demo", "--imaging-delay-ms", "-5"],
                       capture_output=True, text=True, timeout=WAIT_S, env={**os.environ, "PYTHONPATH": SRC})
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [
        "echoguide demo: error: --imaging-delay-ms must be >= 0 (ms), got -5 (see echoguide demo --help)"]


def test_writable_dir_probe_leaves_nothing_and_creates_nothing(tmp_path):
    assert A.writable_dir(str(tmp_path / "a" / "b")) == tmp_path / "a" / "b"
    assert list(tmp_path.iterdir()) == []
    assert A.writable_dir(str(tmp_path)) == tmp_path and list(tmp_path.iterdir()) == []
    (tmp_path / "f").write_text("x")
    with pytest.raises(argparse.ArgumentTypeError, match="exists and is not a folder"):
        A.writable_dir(str(tmp_path / "f"))


# ------------------------------------------------------------------------------------------------------------
# no silent overwrite
# ------------------------------------------------------------------------------------------------------------

def test_simulate_refuses_an_existing_file_without_force(tmp_path, capsys):
    out = tmp_path / "x.seq.nrrd"
    out.write_bytes(b"an earlier recording")
    rc, _, err = _run(["simulate", "--scene", "tank", "--frames", "1", "--out", str(out), "--quiet"], capsys)
    assert rc == 2 and f"--out {out} exists; pass --force" in err and len(err.splitlines()) == 1
    assert out.read_bytes() == b"an earlier recording"
    assert _listing(tmp_path) == ["x.seq.nrrd"]


def test_simulate_refuses_an_existing_sidecar_without_force(tmp_path, capsys):
    (tmp_path / "x.seq.json").write_text("{}")
    rc, _, err = _run(["simulate", "--scene", "tank", "--frames", "1", "--out", str(tmp_path / "x.seq.nrrd")],
                      capsys)
    assert rc == 2 and "x.seq.json exists; pass --force" in err


@pytest.mark.parametrize("argv", [
    ["experiment", "bode", "--quick", "--out", "{out}"],
    ["experiment", "servo", "--quick", "--out", "{out}"],
    ["experiment", "tank", "--quick", "--out", "{out}"],
    ["experiment", "mitral-pca", "--out", "{out}"],
    ["render", "{tmp}/rec.seq.nrrd", "--out", "{out}"],
    ["validate", "{tmp}", "--out", "{out}"],
    ["demo", "--headless", "--report", "{out}"],
])
def test_an_output_folder_that_holds_files_is_refused_without_force(argv, tmp_path, capsys):
    (tmp_path / "rec.seq.nrrd").write_bytes(b"NRRD0004\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "servo.json").write_text("an earlier run")
    argv = [a.replace("{out}", str(out)).replace("{tmp}", str(tmp_path)) for a in argv]
    rc, _, err = _run(argv, capsys)
    assert rc == 2 and f"{out} already holds servo.json; pass --force" in err and len(err.splitlines()) == 1
    assert _listing(out) == ["servo.json"] and (out / "servo.json").read_text() == "an earlier run"


def test_offline_demo_refuses_to_replace_its_files_but_shares_a_folder(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "demo.seq.nrrd").write_bytes(b"an earlier run")
    rc, _, err = _run(["demo", "--offline", "--out", str(tmp_path), "--quiet"], capsys)
    assert rc == 2 and "already holds demo.seq.nrrd; pass --force" in err
    assert (tmp_path / "demo.seq.nrrd").read_bytes() == b"an earlier run"


def test_default_output_folders_never_overwrite_an_earlier_run(tmp_path):
    root = tmp_path / "echoguide-out"
    assert A.default_out_dir("servo", root) == root / "servo"
    (root / "servo").mkdir(parents=True)
    assert A.default_out_dir("servo", root) == root / "servo"  # empty: free
    (root / "servo" / "servo.json").write_text("{}")
    assert A.default_out_dir("servo", root) == root / "servo-2"
    (root / "servo-2").mkdir()
    (root / "servo-2" / "x").write_text("")
    assert A.default_out_dir("servo", root) == root / "servo-3"
    assert A.default_out_dir("demo", root, files=("demo.seq.nrrd",)) == root / "demo"


def test_the_readmes_two_servo_commands_write_two_folders(tmp_path, monkeypatch):
    """README: ``experiment servo --bpm 20 40 60 --json`` then ``experiment servo --predictor all ...``: the
    second run goes to echoguide-out/servo-2 (the folder is chosen first thing; the run itself is stubbed)."""
    import echoguide.experiments.servo as servo

    monkeypatch.chdir(tmp_path)
    seen = []

    class Stop(Exception):
        pass

    def fake_run(out, **kw):
        seen.append(Path(out))
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "servo.json").write_text("{}")
        raise Stop

    monkeypatch.setattr(servo, "run_servo_experiment", fake_run)
    for argv in (["experiment", "servo", "--bpm", "20", "40", "60", "--json"],
                 ["experiment", "servo", "--predictor", "all", "--bpm", "60", "90", "120", "--json"]):
        with pytest.raises(Stop):
            main(argv)
    assert seen == [Path("echoguide-out/servo"), Path("echoguide-out/servo-2")]


# ------------------------------------------------------------------------------------------------------------
# help, defaults, per-experiment help, spellings, scene names
# ------------------------------------------------------------------------------------------------------------

def _parsers(parser, path=("echoguide",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_option_has_help_and_shows_its_default():
    formatter = A.HelpFormatter("x")
    seen = 0
    for path, parser in _parsers(build_parser()):
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
                continue
            seen += 1
            name = " ".join(path) + " " + (action.option_strings or [action.dest])[0]
            assert action.help and action.help.strip(), f"{name}: no help"
            if action.option_strings and action.default is not None and not isinstance(action.default, bool):
                assert "default" in formatter._get_help_string(action), f"{name}: default not shown"
    assert seen > 90


def test_each_experiment_has_its_own_help(capsys):
    def help_of(*argv):
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--help"])
        assert exc.value.code == 0
        return capsys.readouterr().out

    servo = help_of("experiment", "servo")
    assert "--stroke-mm" in servo and "--registration" in servo and "(default: 0)" in servo
    for name in ("tank", "bode", "mitral-pca"):
        text = help_of("experiment", name)
        assert "--stroke-mm" not in text and "--predictor" not in text and "--out" in text, name
    assert "--quick" not in help_of("experiment", "mitral-pca") and "--seed" not in help_of("experiment", "bode")
    text = help_of("bench")
    assert "track (about 70 s): instrument tracking" in text and "stream (about 90 s):" in text  # what and how long
    assert "(default: 8)" in help_of("serve")


SPELLINGS = [  # README.md's commands and the tests' (their files need not exist for parsing but where checked)
    ["demo", "--headless", "--duration", "20", "--json"],
    ["demo", "--scene", "tank"],
    ["demo", "--offline"],
    ["demo", "--source", "igtl://HOST:18944"],
    ["demo", "--headless", "--source", "igtl://:18944?listen"],
    ["simulate", "--scene", "tank", "--frames", "3", "--out", "{tmp}/t.seq.nrrd", "--preview", "--json", "--quiet"],
    ["simulate", "--scene", "beating-heart", "--frames", "2", "--out", "{tmp}/h.seq.nrrd", "--probe", "modern",
     "--pyramidal", "--instrument", "anchor-driver", "--material", "tape_steel"],
    ["bench", "sim", "--json"], ["bench", "track", "--json", "--quick"], ["bench", "stream", "--json"],
    ["experiment", "tank"],
    ["experiment", "servo", "--bpm", "20", "40", "60", "--json"],
    ["experiment", "servo", "--predictor", "all", "--bpm", "60", "90", "120", "--json"],
    ["experiment", "servo", "--registration", "thesis", "--bpm", "60", "--json"],
    ["experiment", "servo", "--probe-drift", "1", "--predictor", "ekg-fourier", "--bpm", "60", "--json"],
    ["experiment", "bode", "--json"], ["experiment", "bode", "--quick", "--json", "--out", "{tmp}/b"],
    ["experiment", "mitral-pca", "--json"],
    ["serve", "--port", "18944"],
    ["record", "--source", "igtl://HOST:18944", "--out", "{tmp}/r.seq.nrrd"],
    ["validate", "{tmp}"], ["validate", "{tmp}", "--json"], ["validate", "{tmp}", "--gate", "thesis"],
]


@pytest.mark.parametrize("argv", SPELLINGS, ids=[" ".join(a[:2]) for a in SPELLINGS])
def test_documented_spellings_still_parse(argv, tmp_path):
    args = build_parser().parse_args([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert callable(args.func)


def test_one_set_of_scene_names_with_the_old_spellings_as_aliases(tmp_path):
    parse = build_parser().parse_args
    assert parse(["demo"]).scene == "beating-heart"
    assert parse(["demo", "--scene", "heart"]).scene == "beating-heart"
    assert parse(["demo", "--scene", "tank"]).scene == "servo-tank"  # the demo's tank was always the servo tank
    assert parse(["demo", "--scene", "servo-tank"]).scene == "servo-tank"
    sim = ["--frames", "1", "--out", str(tmp_path / "x.seq.nrrd")]
    assert parse(["simulate", "--scene", "heart", *sim]).scene == "beating-heart"
    assert parse(["simulate", "--scene", "tank", *sim]).scene == "tank"
    from echoguide.demo import SCENE_ALIASES, SCENES
    from echoguide.sim import SCENES as SIM_SCENES

    assert set(SCENES) <= set(SIM_SCENES) == set(A.SCENE_NAMES)
    assert set(SCENE_ALIASES.values()) <= set(SCENES)


# ------------------------------------------------------------------------------------------------------------
# progress: on stderr for every long command, also with --json (stdout stays one JSON object), off with --quiet
# ------------------------------------------------------------------------------------------------------------

def test_bench_shows_its_phases_on_stderr_and_keeps_stdout_json(monkeypatch, capsys):
    import echoguide.benchmarks as benchmarks

    def fake(*, quick=False, progress=None):
        progress("phase one")
        progress("phase two")
        return {"benchmark": "sim", "quick": quick}

    monkeypatch.setitem(benchmarks.BENCHMARKS, "sim", fake)
    rc, out, err = _run(["bench", "sim", "--json"], capsys)
    assert rc == 0 and json.loads(out) == {"benchmark": "sim", "quick": False}
    shown = [part for part in err.replace("\r", "\n").splitlines() if part.strip()]
    assert "bench sim: 00:00 elapsed (about 15 s), phase one" in shown
    assert shown[-1].startswith("bench sim: 00:0") and shown[-1].endswith("elapsed (about 15 s), phase two")
    rc, out, err = _run(["bench", "sim", "--json", "--quick", "--quiet"], capsys)
    assert rc == 0 and json.loads(out)["quick"] is True and err == ""


@pytest.mark.parametrize("quiet", [False, True])
def test_experiment_progress_goes_to_stderr_also_with_json(quiet, tmp_path, capsys):
    rc, out, err = _run(["experiment", "bode", "--quick", "--json", "--out", str(tmp_path / "b"),
                         *(["--quiet"] if quiet else [])], capsys)
    assert rc == 0 and json.loads(out)["experiment"] == "bode"  # stdout: the JSON object only
    if quiet:
        assert err == ""
    else:
        assert re.search(r"bode: 100%[^\r\n]*16/16", err), err  # one step per frequency


# ------------------------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM: one line, 130 / 143, no traceback, no leaked shared memory, outputs untouched
# ------------------------------------------------------------------------------------------------------------

class _Reader:
    """Collects a pipe's text in a thread; :meth:`wait_for` waits (bounded) until a pattern appears."""

    def __init__(self, stream):
        self.text = ""
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream):
        while True:
            chunk = stream.read1(4096) if hasattr(stream, "read1") else stream.read(1)
            if not chunk:
                break
            with self._cond:
                self.text += chunk.decode("utf-8", "replace")
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def wait_for(self, pattern: str, timeout: float = WAIT_S) -> re.Match:
        with self._cond:
            ok = self._cond.wait_for(lambda: re.search(pattern, self.text) or getattr(self, "_closed", False),
                                     timeout)
            m = re.search(pattern, self.text)
        assert m, f"{pattern!r} not seen (closed: {getattr(self, '_closed', False)}, waited: {ok}):\n{self.text}"
        return m

    def finish(self, timeout: float = 60.0) -> str:
        self._thread.join(timeout)
        return self.text


def _start(*argv):
    proc = subprocess.Popen([sys.executable, "-m", "echoguide.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": SRC})
    return proc, _Reader(proc.stdout), _Reader(proc.stderr)


def _stop(proc, sig) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def _other_lines(err: str, progress: str) -> list[str]:
    """stderr's lines that are not progress-bar updates (those that begin with ``progress``)."""
    return [ln for part in err.splitlines() for ln in [part.split("\r")[-1].strip()]
            if ln and not ln.startswith(progress)]


@pytest.mark.slow
@pytest.mark.parametrize("sig, rc, word", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                           (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_simulate_stops_on_a_signal_with_one_line_and_leaves_the_output_unchanged(sig, rc, word, tmp_path):
    out = tmp_path / "x.seq.nrrd"
    out.write_bytes(b"an earlier recording")
    proc, stdout, stderr = _start("simulate", "--scene", "tank", "--frames", "100000", "--out", str(out), "--force")
    try:
        stderr.wait_for(r"simulating tank:[^\r\n]*\b[1-9]\d*/100000")  # the first volume is done
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, sig) == rc
    err = stderr.finish()
    assert "Traceback" not in err and "leaked" not in err
    assert _other_lines(err, "simulating tank") == [f"echoguide simulate: {word}"]
    assert stdout.finish() == ""
    assert out.read_bytes() == b"an earlier recording"
    assert _listing(tmp_path) == ["x.seq.nrrd"]  # no temporary file left either


@pytest.mark.slow
@pytest.mark.parametrize("fresh", [True, False], ids=["new folder", "earlier run with --force"])
def test_an_interrupted_experiment_leaves_no_empty_folder_and_earlier_files_unchanged(fresh, tmp_path):
    out = tmp_path / "servo"
    if not fresh:
        out.mkdir()
        (out / "servo.json").write_text("an earlier run")
    proc, stdout, stderr = _start("experiment", "servo", "--quick", "--out", str(out), *([] if fresh else ["--force"]))
    try:
        stderr.wait_for(r"servo: +0%")  # its progress bar: the runs have started
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGINT) == 130
    err = stderr.finish()
    assert "Traceback" not in err and _other_lines(err, "servo:") == ["echoguide experiment servo: interrupted (Ctrl-C)"]
    if fresh:
        assert not out.exists()
    else:
        assert _listing(out) == ["servo.json"] and (out / "servo.json").read_text() == "an earlier run"


def _recording(path: Path, n: int = 400) -> Path:
    """A recording of ``n`` small random volumes (enough frames for a render to be interrupted midway)."""
    import numpy as np

    from echoguide import io
    from echoguide.volume import Volume

    rng = np.random.default_rng(0)
    us_from_ijk = np.diag([0.5, 0.5, 0.5, 1.0])
    io.write_sequence(path, [Volume(rng.integers(0, 255, (48, 32, 32), dtype=np.uint8), us_from_ijk,
                                    timestamp_s=0.04 * k, frame_index=k) for k in range(n)])
    return path


# each long command: its arguments, its progress bar's name and the pattern that shows the work under way, an
# earlier run's file in its output folder that the interrupted run (let into the folder by --force) must leave
# as it was, and what it prints on stdout before the work starts
LONG_COMMANDS = {
    "bench": (["bench", "sim"], "bench sim:", r"bench sim: \d\d:\d\d elapsed", None, ""),
    "demo --offline": (["demo", "--offline", "--seconds", "60", "--out", "{out}", "--force"], "simulating beating-heart:",
                       r"simulating beating-heart:[^\r\n]*\b[1-9]\d*/1500", "demo.seq.nrrd",
                       "echoguide demo: simulating 60 s of a beating heart at 60 bpm (1500 volumes of 128x48x204 voxels)"),
    "render": (["render", "{rec}", "--width", "320", "--height", "240", "--out", "{out}", "--force"], "rendering mono:",
               r"rendering mono:[^\r\n]*\b[1-9]\d*/400", "notes.txt", ""),
    "validate": (["validate", "{physics}", "--out", "{out}", "--force"], "validate:", r"validate:[^\r\n]*\b[1-9]\d*/",
                 "validate.json", ""),
    "experiment tank": (["experiment", "tank", "--quick", "--out", "{out}", "--force"], "tank:",
                        r"tank:[^\r\n]*\b[1-9]\d*/", "tank.json", ""),
    "experiment bode": (["experiment", "bode", "--out", "{out}", "--force"], "bode:", r"bode:[^\r\n]*\b[1-9]\d*/40",
                        "bode.json", ""),
    "experiment mitral-pca": (["experiment", "mitral-pca", "--out", "{out}", "--force"], "mitral-pca:",
                              r"mitral-pca:[^\r\n]*\b[1-9]\d*/", "mitral_pca.json", ""),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(LONG_COMMANDS))
def test_ctrl_c_stops_each_long_command_with_one_line_and_leaves_earlier_output_unchanged(name, tmp_path):
    """Issue 22: Ctrl-C on each long command: exit status 130, one line, no traceback, nothing on stdout
    past what it printed before its work (no half-written JSON), and an earlier run's file in its output
    folder unchanged. (simulate and experiment servo: the tests above; the live demo: the one below.)"""
    from echoguide.benchmarks import physics_set_folder

    argv, bar, started, keep, printed = LONG_COMMANDS[name]
    out = tmp_path / "out"
    out.mkdir()
    if keep is not None:
        (out / keep).write_text("an earlier run")
    rec = _recording(tmp_path / "rec.seq.nrrd") if "{rec}" in argv else None
    argv = [a.replace("{out}", str(out)).replace("{rec}", str(rec)).replace("{physics}", str(physics_set_folder()))
            for a in argv]
    proc, stdout, stderr = _start(*argv)
    try:
        stderr.wait_for(started)  # its progress line: the work is under way
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGINT) == 130
    err = stderr.finish()
    prefix = "echoguide " + " ".join(argv[:2] if argv[0] == "experiment" else argv[:1])
    assert "Traceback" not in err and "leaked" not in err, err
    assert _other_lines(err, bar) == [f"{prefix}: interrupted (Ctrl-C)"], err
    assert stdout.finish().strip() == printed
    if keep is not None:
        assert (out / keep).read_text() == "an earlier run"


@pytest.mark.slow
@pytest.mark.realtime
def test_demo_stops_on_sigterm_and_frees_its_shared_memory(tmp_path):
    """The live demo with its tracker and scanner child processes (shared-memory blocks): SIGTERM stops it as
    Ctrl-C does (children stopped, blocks freed, the report written), exit status 143."""
    rep = tmp_path / "rep"
    proc, stdout, stderr = _start("demo", "--headless", "--scene", "servo-tank", "--duration", "3600",
                                  "--report", str(rep))
    try:
        stdout.wait_for(r"(?m)^t +\d+\.\d s \| volumes")  # the loop runs (children started, blocks allocated)
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGTERM) == 143
    err, out = stderr.finish(), stdout.finish()
    assert "Traceback" not in err and "leaked shared_memory" not in err, err
    assert "echoguide demo: stopping" in out and (rep / "report.html").exists()


# ------------------------------------------------------------------------------------------------------------
# status lines while connecting or waiting for a sender; the one-time compile line
# ------------------------------------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.realtime
def test_record_says_it_is_connecting_and_retrying(tmp_path):
    port = _free_port()  # nothing listens there
    out = tmp_path / "r.seq.nrrd"
    proc, stdout, stderr = _start("record", "--source", f"igtl://127.0.0.1:{port}", "--out", str(out))
    try:
        stderr.wait_for(rf"echoguide record: connecting to 127\.0\.0\.1:{port} \(OpenIGTLink\)\.\.\.")
        stderr.wait_for(rf"echoguide record: connecting to 127\.0\.0\.1:{port}\.\.\. refused, retrying in "
                        r"\d+\.\d s")
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGINT) == 130
    err = stderr.finish()
    assert "Traceback" not in err and "stopped before any volume was received; nothing written" in err
    assert err.strip().splitlines()[-1].endswith("nothing written")  # its own last line; exit status 130
    assert not out.exists()


@pytest.mark.realtime
def test_record_says_it_is_waiting_for_a_sender_and_who_connected(tmp_path):
    from echoguide.stream.transport import IgtlClient

    out = tmp_path / "r.seq.nrrd"
    proc, stdout, stderr = _start("record", "--source", "igtl://127.0.0.1:0?listen", "--out", str(out))
    try:
        port = int(stderr.wait_for(r"waiting for a sender on 127\.0\.0\.1:(\d+)").group(1))
        client = IgtlClient("127.0.0.1", port)
        try:
            assert client.wait_connected(WAIT_S)
            stderr.wait_for(r"echoguide record: sender connected from 127\.0\.0\.1:\d+")
        finally:
            client.close()
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGTERM) == 143
    assert "Traceback" not in stderr.finish()


@pytest.mark.realtime
def test_serve_says_where_it_listens_and_who_connects_and_leaves():
    from echoguide.stream.transport import IgtlClient

    proc, stdout, stderr = _start("serve", "--port", "0")
    try:
        port = int(stdout.wait_for(r"echoguide serve: listening on 127\.0\.0\.1:(\d+)").group(1))
        stderr.wait_for(rf"echoguide serve: waiting for a client on 127\.0\.0\.1:{port} \(OpenIGTLink\)\.\.\.")
        client = IgtlClient("127.0.0.1", port, reconnect=False)
        try:
            assert client.wait_connected(WAIT_S)
            peer = stderr.wait_for(r"echoguide serve: client connected from (127\.0\.0\.1:\d+)").group(1)
        finally:
            client.close()
        stderr.wait_for(rf"echoguide serve: client {re.escape(peer)} disconnected; waiting for a client\.\.\.")
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGINT) == 130
    assert "Traceback" not in stderr.finish()


@pytest.mark.realtime
def test_serve_says_it_is_connecting_to_a_sender_and_retrying():
    port = _free_port()  # nothing listens there
    proc, stdout, stderr = _start("serve", "--source", f"igtl://127.0.0.1:{port}", "--port", "0")
    try:
        stderr.wait_for(rf"echoguide serve: connecting to 127\.0\.0\.1:{port} \(OpenIGTLink\)\.\.\.")
        stderr.wait_for(rf"echoguide serve: connecting to 127\.0\.0\.1:{port}\.\.\. no answer yet \(\d+ attempts?\), "
                        "retrying")
    except BaseException:
        proc.kill()
        raise
    assert _stop(proc, signal.SIGTERM) == 143
    assert "Traceback" not in stderr.finish()


def test_demo_announces_the_first_compile_once(monkeypatch):
    import echoguide.demo as demo

    lines = []

    class Built(Exception):
        pass

    def build(**kw):
        raise Built

    monkeypatch.setattr(demo, "build_demo", build)
    monkeypatch.setattr(demo, "kernels_cached", lambda: False)
    with pytest.raises(Built):
        demo.run_demo(headless=True, status=lines.append)
    assert lines == ["compiling kernels (first run only; 30-60 s)..."]
    lines.clear()
    monkeypatch.setattr(demo, "kernels_cached", lambda: True)
    with pytest.raises(Built):
        demo.run_demo(headless=True, status=lines.append)
    assert lines == []


def test_kernels_cached_reads_numbas_on_disk_index(monkeypatch):
    import echoguide.demo as demo

    assert demo.kernels_cached() in (True, False)  # imports the kernel modules before os.path is patched
    monkeypatch.setattr(demo.os.path, "exists", lambda p: False)
    assert demo.kernels_cached() is False
    monkeypatch.setattr(demo.os.path, "exists", lambda p: True)
    assert demo.kernels_cached() is True
