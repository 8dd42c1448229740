"""The package's layering, read from the code: each rule of docs/ARCHITECTURE.md is a one-way import.

Every ``import`` and ``from ... import`` anywhere in a module counts, at the top or inside a function
(a deferred import is still a dependency). The rules:

- ``sim/`` (the simulator) imports none of ``track/``, ``robot/``, ``render/``, ``stream/``, ``web/``,
  ``runtime/`` or the orchestration above them (``pipeline``, ``demo``, ``cli``, ``experiments``, ...);
- ``track/`` and ``render/`` import only ``volume``, ``geometry``, the instrument's marker description
  (``markers``, shared with the simulator as data) and their own modules and kernels;
- ``robot/`` never imports ``sim/``;
- ``stream/`` never imports ``sim/``;
- ``devices/`` (the device interfaces) imports only ``volume`` and ``geometry``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import echoguide

PACKAGE = Path(echoguide.__file__).parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every echoguide module ``path`` imports (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # ``from echoguide import geometry``
    return {m for m in out if m == "echoguide" or m.startswith("echoguide.")}


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def _area(module: str) -> str:
    """``echoguide.track.radon`` -> ``track``; ``echoguide.geometry`` -> ``geometry``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _modules_that_exist(graph) -> set[str]:
    return set(graph)


def _violations(graph, areas: set[str], allowed) -> list[str]:
    known = _modules_that_exist(graph)
    bad = []
    for mod, deps in graph.items():
        if _area(mod) not in areas:
            continue
        for dep in deps:
            if dep not in known and dep.rsplit(".", 1)[0] in known:
                dep = dep.rsplit(".", 1)[0]  # ``from echoguide.x import name``: the module is echoguide.x
            if dep == "echoguide" or dep not in known:
                continue
            if not allowed(mod, dep):
                bad.append(f"{mod} imports {dep}")
    return sorted(set(bad))


GRAPH = _graph()


def test_the_graph_sees_the_known_imports():
    """The parser is not vacuous: it finds imports at the top and deferred ones."""
    assert "echoguide.track.radon" in GRAPH["echoguide.track.instrument"]
    assert "echoguide.runtime.tracker_process" in GRAPH["echoguide.runtime.workers"]  # inside a method
    assert "echoguide.geometry" in GRAPH["echoguide.sim.rigs"]  # ``from echoguide import geometry``
    # and a rule would catch a violation
    assert _violations({"echoguide.sim.x": {"echoguide.track.radon"}, "echoguide.track.radon": set()},
                       {"sim"}, lambda m, d: _area(d) != "track") == ["echoguide.sim.x imports echoguide.track.radon"]


ABOVE_SIM = {"track", "robot", "render", "stream", "web", "runtime", "pipeline", "demo", "cli", "experiments",
             "validation", "benchmarks", "report", "preview", "stream_bench", "_cli_args", "lsl"}


def test_sim_imports_nothing_above_it():
    assert _violations(GRAPH, {"sim"}, lambda m, d: _area(d) not in ABOVE_SIM) == []


@pytest.mark.parametrize("area", ["track", "render"])
def test_track_and_render_import_only_volume_geometry_and_their_own(area):
    allowed = {area, "volume", "geometry", "markers"}
    assert _violations(GRAPH, {area}, lambda m, d: _area(d) in allowed) == []


@pytest.mark.parametrize("area", ["robot", "stream"])
def test_robot_and_stream_never_import_the_simulator(area):
    assert _violations(GRAPH, {area}, lambda m, d: _area(d) != "sim") == []


def test_device_interfaces_import_only_volume_and_geometry():
    assert _violations(GRAPH, {"devices"}, lambda m, d: _area(d) in {"devices", "volume", "geometry"}) == []


def test_importing_stream_loads_no_simulator_and_no_numba():
    """``import echoguide.stream`` (a lab's OpenIGTLink tools) loads neither the simulator nor numba."""
    code = ("import sys, echoguide.stream\n"
            "bad = sorted(m for m in sys.modules if m == 'numba' or m.startswith(('echoguide.sim', 'numba.')))\n"
            "print(repr(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_the_real_time_loops_and_device_bridges_load_no_simulator():
    """A lab's loop (RealtimeServo on its own devices) runs without the simulator or numba loaded."""
    code = ("import sys, echoguide.runtime.servo_loop, echoguide.runtime.tracking_loop, echoguide.stream.robot_bridge,"
            " echoguide.lsl, echoguide.devices\n"
            "bad = sorted(m for m in sys.modules if m == 'numba' or m.startswith(('echoguide.sim', 'numba.')))\n"
            "print(repr(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
