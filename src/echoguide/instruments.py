"""Instrument description files: the instrument the trackers look for, as a user describes it.

A description gives the physical instrument: shaft diameter, length and the passive markers'
layout (thesis section 3.2.3, Fig. 3.3: two rings near the tip and a helical band behind them).
It holds no simulator concept (what the shaft or the markers are made of is the simulator's:
:meth:`echoguide.sim.Instrument.from_description`) and no tracker tuning (the gates' settings
stay :class:`~echoguide.track.InstrumentModel`'s defaults): the tracker's model of a description
is ``InstrumentModel.from_instrument(description)``.

Files are TOML (``.toml``, read with the standard library's :mod:`tomllib`: comments, so a file
can say where its numbers come from) or JSON (``.json``: what other programs write most easily);
both hold the same document. The examples shipped in ``echoguide/data/instruments/`` are
:data:`SHIPPED` (``load_instrument("anchor-driver")``, ``echoguide ... --instrument rod-5mm``).

Schema, format ``echoguide-instrument/1`` (lengths in mm; offsets along the shaft from the tip)::

    format = "echoguide-instrument/1"   # optional; if given, exactly this
    name = "anchor-driver"              # optional, 1-64 characters (default: the file's name)
    description = "free text"           # optional
    diameter_mm = 2.1                   # required, [0.5, 15]: the shaft's outer diameter
    length_mm = 250.0                   # required, [20, 2000]: tip to handle end, past the markers

    [markers]                           # optional: none for a plain shaft (no tip from markers, no roll)
    band_width_mm = 1.2                 # required, > 0: width along the shaft of each ring and of the helix
    height_mm = 0.8                     # required, [0, 5]: how far the markers stand proud of the shaft
    [[markers.rings]]                   # exactly two rings, tip side first
    offset_mm = 3.0                     # required, >= 0: ring centre from the tip (the tip is found from it)
    [[markers.rings]]
    offset_mm = 8.0                     # > rings[0].offset_mm + band_width_mm (rings apart)
    [markers.helix]                     # one helical turn
    start_mm = 11.0                     # > rings[1].offset_mm + band_width_mm
    pitch_mm = 10.0                     # > 0: the turn's length along the shaft

In JSON the same keys nest as objects (``"markers": {"rings": [{"offset_mm": 3.0}, ...],
"helix": {...}}``; ``"markers": null`` for none). Every number must be finite (no booleans);
an unknown key is refused (a misspelt key would otherwise go unnoticed); the helix must end
before the shaft does. The layout is the tracker's marker model
(:class:`~echoguide.markers.MarkerLayout`): the helix seen at ``start_mm + pitch_mm * alpha /
(2 pi)`` from the tip, ``alpha`` the azimuth facing the probe.

A malformed file raises :class:`InstrumentFileError`, a ValueError whose message is one line
naming the file and the field, e.g. ``tool.toml: markers.rings[1].offset_mm must be >= 0 (mm),
got -3``. Ranges: the diameter is what the tracker's cross-section gate accepts; a shaft under
20 mm is never seen long enough to be detected (``InstrumentModel.min_visible_length_mm``); over
2 m is a unit slip.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from echoguide.markers import MarkerLayout

__all__ = ["InstrumentDescription", "InstrumentFileError", "load_instrument", "instrument_from_dict", "SHIPPED",
           "FORMAT", "MAX_FILE_BYTES"]

FORMAT = "echoguide-instrument/1"
"""The schema this module reads (the document's optional ``format``)."""

SHIPPED = ("anchor-driver", "servo-anchor-driver", "rod-5mm")
"""Examples in the package data: the thesis' chapter 3 anchor driver (2.1 mm, markers), its chapter 4
servo anchor driver (1.5 mm, markers) and the plain 5 mm coated rod of ``validation/physics``."""

MAX_FILE_BYTES = 64 * 1024
"""Larger files are refused unread (a description is a few hundred bytes)."""

DIAMETER_RANGE_MM = (0.5, 15.0)
LENGTH_RANGE_MM = (20.0, 2000.0)
MAX_MARKER_HEIGHT_MM = 5.0
N_RINGS = 2


class InstrumentFileError(ValueError):
    """A malformed instrument description: one line naming the file and the field."""


@dataclass(frozen=True)
class InstrumentDescription:
    """A physical instrument as the trackers know it (see the module docstring for the file schema).

    Parameters
    ----------
    name : the description's name (a shipped example's, or the file's).
    diameter_mm : shaft outer diameter (mm).
    length_mm : shaft length from the tip (mm).
    markers : passive marker layout (offsets from the tip, mm), or None for a plain shaft.
    description : free text.
    """

    name: str
    diameter_mm: float
    length_mm: float
    markers: MarkerLayout | None = None
    description: str = ""

    def to_dict(self) -> dict:
        """The JSON document of this description (:func:`instrument_from_dict` reads it back)."""
        doc = {"format": FORMAT, "name": self.name, "description": self.description,
               "diameter_mm": self.diameter_mm, "length_mm": self.length_mm, "markers": None}
        m = self.markers
        if m is not None:
            doc["markers"] = {"band_width_mm": m.band_width_mm, "height_mm": m.height_mm,
                              "rings": [{"offset_mm": float(o)} for o in m.ring_offsets_mm],
                              "helix": {"start_mm": m.helix_start_mm, "pitch_mm": m.helix_pitch_mm}}
        return doc


def load_instrument(source: str | os.PathLike) -> InstrumentDescription:
    """Read and check an instrument description: a shipped example's name or a ``.toml`` / ``.json`` file.

    ``source``: one of :data:`SHIPPED` (e.g. ``"anchor-driver"``), or the path of a file whose
    name ends in ``.toml`` or ``.json``. Raises :class:`InstrumentFileError` (one line) for an
    unknown name, a missing, unreadable, oversized or unparsable file, or any field of the wrong
    type, unit or range; nothing else is read or kept.
    """
    text = os.fspath(source)
    suffix = Path(text).suffix.lower()
    if suffix not in (".toml", ".json"):
        if text in SHIPPED:
            res = resources.files("echoguide").joinpath("data", "instruments", f"{text}.toml")
            return instrument_from_dict(tomllib.loads(res.read_text(encoding="utf-8")), where=f"{text}.toml",
                                        default_name=text)
        raise InstrumentFileError(f"{text}: not a shipped instrument ({', '.join(SHIPPED)}) nor a FILE.toml or "
                                  "FILE.json")
    path = Path(text)
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise InstrumentFileError(f"{text}: not a file")
        if size > MAX_FILE_BYTES:
            raise InstrumentFileError(f"{text}: {size} bytes, too large for an instrument description "
                                      f"(at most {MAX_FILE_BYTES})")
        raw = path.read_bytes()[: MAX_FILE_BYTES + 1]
    except FileNotFoundError:
        raise InstrumentFileError(f"{text}: no such file") from None
    except OSError as exc:
        raise InstrumentFileError(f"{text}: cannot be read ({exc.strerror or exc})") from None
    if len(raw) > MAX_FILE_BYTES:  # grew since stat
        raise InstrumentFileError(f"{text}: too large for an instrument description (at most {MAX_FILE_BYTES})")
    try:
        body = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InstrumentFileError(f"{text}: not UTF-8 text") from None
    try:
        if suffix == ".toml":
            doc = tomllib.loads(body)
        else:
            doc = json.loads(body, object_pairs_hook=_no_duplicates)
    except tomllib.TOMLDecodeError as exc:
        raise InstrumentFileError(f"{text}: not valid TOML ({_one_line(exc)})") from None
    except json.JSONDecodeError as exc:
        raise InstrumentFileError(f"{text}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") \
            from None
    except _DuplicateKey as exc:
        raise InstrumentFileError(f"{text}: key {exc.args[0]} given twice") from None
    except RecursionError:
        raise InstrumentFileError(f"{text}: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal of more digits than Python converts
        raise InstrumentFileError(f"{text}: not valid {suffix[1:].upper()} ({_one_line(exc)})") from None
    return instrument_from_dict(doc, where=text, default_name=path.name[: -len(suffix)])


def instrument_from_dict(doc, *, where: str = "instrument", default_name: str = "instrument") -> InstrumentDescription:
    """Check a parsed description document (TOML table or JSON object) and build the description.

    Pure: ``where`` (the file's name) and ``default_name`` (the name when the document has none)
    only go into the result and the messages. Raises :class:`InstrumentFileError`.
    """
    c = _Checker(where)
    top = c.table(doc, "")
    c.keys(top, "", required=("diameter_mm", "length_mm"),
           optional=("format", "name", "description", "markers"))
    if "format" in top:
        fmt = c.string(top["format"], "format")
        if fmt != FORMAT:
            c.fail("format", f"must be {FORMAT!r}, got {fmt!r}")
    name = default_name
    if "name" in top:
        name = c.string(top["name"], "name")
        if not (1 <= len(name) <= 64) or not name.isprintable():
            c.fail("name", f"must be 1-64 printable characters, got {name!r}")
    text = c.string(top["description"], "description") if "description" in top else ""
    diameter = c.number(top["diameter_mm"], "diameter_mm", "mm", ge=DIAMETER_RANGE_MM[0], le=DIAMETER_RANGE_MM[1])
    length = c.number(top["length_mm"], "length_mm", "mm", ge=LENGTH_RANGE_MM[0], le=LENGTH_RANGE_MM[1])
    markers = None
    if top.get("markers") is not None:
        markers = _markers(c, top["markers"])
        end = markers.helix_start_mm + markers.helix_pitch_mm + markers.band_width_mm / 2
        if length <= end:
            c.fail("length_mm", f"must be > the helix's end, markers.helix.start_mm + pitch_mm + band_width_mm / 2 "
                                f"= {end:g} (mm), got {length:g}")
    return InstrumentDescription(name=name, diameter_mm=diameter, length_mm=length, markers=markers,
                                 description=text)


def _markers(c: "_Checker", value) -> MarkerLayout:
    m = c.table(value, "markers")
    c.keys(m, "markers", required=("band_width_mm", "height_mm", "rings", "helix"), optional=())
    band = c.number(m["band_width_mm"], "markers.band_width_mm", "mm", gt=0.0)
    height = c.number(m["height_mm"], "markers.height_mm", "mm", ge=0.0, le=MAX_MARKER_HEIGHT_MM)
    rings = m["rings"]
    if not isinstance(rings, list):
        c.fail("markers.rings", f"must be a list of {N_RINGS} rings, got {_kind(rings)}")
    if len(rings) != N_RINGS:
        c.fail("markers.rings", f"must list exactly {N_RINGS} rings (the tracker identifies two rings and the "
                                f"helix), got {len(rings)}")
    offsets = []
    for i, ring in enumerate(rings):
        at = f"markers.rings[{i}]"
        r = c.table(ring, at)
        c.keys(r, at, required=("offset_mm",), optional=())
        if i == 0:
            off = c.number(r["offset_mm"], f"{at}.offset_mm", "mm", ge=0.0)
        else:
            low = offsets[-1] + band
            off = c.number(r["offset_mm"], f"{at}.offset_mm", "mm", gt=low,
                           bound=f"markers.rings[{i - 1}].offset_mm + band_width_mm = {low:g}")
        offsets.append(off)
    h = c.table(m["helix"], "markers.helix")
    c.keys(h, "markers.helix", required=("start_mm", "pitch_mm"), optional=())
    low = offsets[-1] + band
    start = c.number(h["start_mm"], "markers.helix.start_mm", "mm", gt=low,
                     bound=f"markers.rings[{N_RINGS - 1}].offset_mm + band_width_mm = {low:g}")
    pitch = c.number(h["pitch_mm"], "markers.helix.pitch_mm", "mm", gt=0.0)
    return MarkerLayout(ring_offsets_mm=tuple(offsets), helix_start_mm=start, helix_pitch_mm=pitch,
                        band_width_mm=band, height_mm=height)


class _Checker:
    """Type and range checks that raise one-line :class:`InstrumentFileError` messages for ``where``."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, field: str, problem: str):
        raise InstrumentFileError(f"{self.where}: {field + ' ' if field else ''}{problem}")

    def table(self, value, field: str) -> Mapping:
        if not isinstance(value, Mapping):
            self.fail(field, f"must be a table (a JSON object), got {_kind(value)}")
        return value

    def keys(self, table: Mapping, field: str, *, required, optional) -> None:
        prefix = f"{field}." if field else ""
        for key in table:
            if key not in required and key not in optional:
                allowed = ", ".join((*required, *optional))
                self.fail("", f"unknown key {prefix}{key} (allowed{' in ' + field if field else ''}: {allowed})")
        for key in required:
            if key not in table:
                self.fail(f"{prefix}{key}", "is missing")

    def string(self, value, field: str) -> str:
        if not isinstance(value, str):
            self.fail(field, f"must be a string, got {_kind(value)}")
        return value

    def number(self, value, field: str, unit: str, *, gt=None, ge=None, le=None, bound: str | None = None) -> float:
        u = f" ({unit})"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"must be a number{u}, got {_kind(value)}")
        try:
            v = float(value)
        except OverflowError:  # a TOML or JSON integer beyond any float
            v = math.inf
        if not math.isfinite(v):
            self.fail(field, f"must be a finite number{u}, got {_kind(value)}")
        if gt is not None and not v > gt:
            self.fail(field, f"must be > {bound or f'{gt:g}'}{u}, got {v:g}")
        if ge is not None and le is not None and not ge <= v <= le:
            self.fail(field, f"must be in [{ge:g}, {le:g}]{u}, got {v:g}")
        if ge is not None and not v >= ge:
            self.fail(field, f"must be >= {ge:g}{u}, got {v:g}")
        if le is not None and not v <= le:
            self.fail(field, f"must be <= {le:g}{u}, got {v:g}")
        return v


def _kind(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, str):
        return f"a string ({value[:40]!r})"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, int):
        return str(value) if abs(value) < 10**15 else "a very large integer"
    return type(value).__name__


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())
