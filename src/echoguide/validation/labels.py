"""Labelled volumes: a folder of ``.nrrd`` / ``.seq.nrrd`` files with JSON ground truth.

This is the input of ``echoguide validate`` and of the physics validation
set (``validation/physics/``). A single volume ``NAME.nrrd`` has its labels
in ``NAME.json``; a recording ``NAME.seq.nrrd`` has them in the frames of
its sidecar ``NAME.seq.json`` (:func:`echoguide.io.sidecar_path`), one
object per volume. The label object (format ``"echoguide-labels/1"``)::

    {
      "format": "echoguide-labels/1",
      "instrument": null | {
          "diameter_mm": 5.0,
          "tip_mm": [x, y, z],            # tip on the shaft's axis, us frame, mm
          "direction": [dx, dy, dz],      # unit axis from the tip toward the handle
          "roll_rad": 0.5 | null,         # echoguide.geometry.frame_from_axis convention
          "markers": null | {"ring_offsets_mm": [3, 8], "helix_start_mm": 11,
                             "helix_pitch_mm": 10, "band_width_mm": 1.2, "height_mm": 0.8}
      },
      "target": null | {"position_mm": [x, y, z], "normal": [nx, ny, nz]},
      "field_of_view": {"kind": "linear"}          # optional: the imaging geometry, for the report
                     | {"kind": "sector", "apex_mm": [x, y, z], "half_angles_deg": [lateral, elevation] | null}
    }

``field_of_view`` (:class:`echoguide.volume.FieldOfView`) is ground truth for the
report only (pyramidal volumes are summarised apart); the trackers are never
given it, they see the volume as a scanner stream would deliver it.
``instrument: null`` states that the volume has no instrument (a pose found
there is a false pose); the same for ``target``. Every other key is kept but
not read (simulation parameters, notes). Coordinates are in the volume's us
frame (the frame of its ``us_from_ijk``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from echoguide import io
from echoguide.markers import MarkerLayout
from echoguide.volume import FieldOfView, Volume

__all__ = ["LabelError", "InstrumentLabel", "TargetLabel", "LabelledVolume", "parse_labels",
           "load_labelled_folder", "LABEL_FORMAT"]

LABEL_FORMAT = "echoguide-labels/1"

#: sidecar size limit (bytes): labels are small; a huge file is not a sidecar
_MAX_SIDECAR_BYTES = 16 * 2 ** 20


class LabelError(ValueError):
    """A label sidecar is missing, malformed or inconsistent (the message names the file and the key)."""


@dataclass(frozen=True)
class InstrumentLabel:
    diameter_mm: float
    tip_mm: np.ndarray
    direction: np.ndarray
    roll_rad: float | None = None
    markers: MarkerLayout | None = None


@dataclass(frozen=True)
class TargetLabel:
    position_mm: np.ndarray
    normal: np.ndarray | None = None


@dataclass(frozen=True)
class LabelledVolume:
    name: str
    volume: Volume
    instrument: InstrumentLabel | None
    target: TargetLabel | None
    field_of_view: FieldOfView | None
    extra: dict

    @property
    def geometry(self) -> str:
        """``"pyramidal"`` (a sector with half angles: voxels outside it are not imaged) or ``"box"``."""
        fov = self.field_of_view
        return "pyramidal" if fov is not None and fov.half_angles_deg is not None else "box"


def _fail(where, message):
    return LabelError(f"{where}: {message}")


def _vec(obj, key, where, *, unit=False):
    if key not in obj:
        raise _fail(where, f"missing key {key!r}")
    try:
        v = np.array(obj[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(where, f"{key!r} must be a list of 3 numbers, got {obj[key]!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise _fail(where, f"{key!r} must be a list of 3 finite numbers, got {obj[key]!r}")
    if unit:
        n = float(np.linalg.norm(v))
        if not n > 0:
            raise _fail(where, f"{key!r} must be a non-zero vector")
        if abs(n - 1.0) > 1e-3:
            raise _fail(where, f"{key!r} must be a unit vector (norm {n:.4f})")
        v = v / n
    v.flags.writeable = False
    return v


def _number(obj, key, where, *, positive=False, optional=False):
    value = obj.get(key)
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(where, f"{key!r} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise _fail(where, f"{key!r} must be > 0, got {value!r}")
    return float(value)


def _instrument(obj, where) -> InstrumentLabel | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise _fail(where, f"'instrument' must be an object or null, got {type(obj).__name__}")
    w = where + " instrument"
    markers = obj.get("markers")
    if markers is not None:
        if not isinstance(markers, dict):
            raise _fail(w, "'markers' must be an object or null")
        allowed = {"ring_offsets_mm", "helix_start_mm", "helix_pitch_mm", "band_width_mm", "height_mm"}
        unknown = set(markers) - allowed
        if unknown:
            raise _fail(w, f"unknown marker keys {sorted(unknown)} (allowed: {sorted(allowed)})")
        try:
            kw = dict(markers)
            if "ring_offsets_mm" in kw:
                kw["ring_offsets_mm"] = tuple(float(x) for x in kw["ring_offsets_mm"])
            markers = MarkerLayout(**kw)
        except (TypeError, ValueError) as exc:
            raise _fail(w, f"bad 'markers': {exc}") from None
    return InstrumentLabel(diameter_mm=_number(obj, "diameter_mm", w, positive=True), tip_mm=_vec(obj, "tip_mm", w),
                           direction=_vec(obj, "direction", w, unit=True),
                           roll_rad=_number(obj, "roll_rad", w, optional=True), markers=markers)


def _target(obj, where) -> TargetLabel | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise _fail(where, f"'target' must be an object or null, got {type(obj).__name__}")
    w = where + " target"
    normal = _vec(obj, "normal", w, unit=True) if obj.get("normal") is not None else None
    return TargetLabel(position_mm=_vec(obj, "position_mm", w), normal=normal)


def _fov(obj, where) -> FieldOfView | None:
    if obj is None:
        return None
    try:
        return FieldOfView.from_dict(obj)
    except (TypeError, ValueError) as exc:
        raise _fail(where, f"bad 'field_of_view': {exc}") from None


def parse_labels(obj, where: str = "labels") -> tuple[InstrumentLabel | None, TargetLabel | None,
                                                     FieldOfView | None]:
    """Validate one label object (see the module docstring); raise :class:`LabelError` naming ``where``."""
    if not isinstance(obj, dict):
        raise _fail(where, f"labels must be a JSON object, got {type(obj).__name__}")
    fmt = obj.get("format", LABEL_FORMAT)
    if fmt != LABEL_FORMAT:
        raise _fail(where, f"unsupported format {fmt!r} (expected {LABEL_FORMAT!r})")
    for key in ("instrument", "target"):
        if key not in obj:
            raise _fail(where, f"missing key {key!r} (use null when the volume has none)")
    return _instrument(obj["instrument"], where), _target(obj["target"], where), _fov(obj.get("field_of_view"), where)


def _read_json(path: Path):
    size = path.stat().st_size
    if size > _MAX_SIDECAR_BYTES:
        raise _fail(path, f"sidecar is {size} bytes, more than {_MAX_SIDECAR_BYTES}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(path, f"not valid JSON: {exc}") from None


def load_labelled_folder(folder) -> list[LabelledVolume]:
    """Every labelled volume in ``folder`` (sorted by file name), validated.

    ``NAME.nrrd`` needs ``NAME.json``; ``NAME.seq.nrrd`` needs label objects in the
    ``frames`` of ``NAME.seq.json`` (one per volume, named ``NAME[k]``).

    Raises
    ------
    LabelError
        If the folder has no labelled volumes, a volume has no sidecar, or a sidecar
        is malformed (the message names the file and the key).
    echoguide.io.RecordingError, OSError
        If a volume file cannot be read.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise LabelError(f"{folder}: not a folder")
    out: list[LabelledVolume] = []
    for path in sorted(folder.iterdir()):
        name = path.name
        if name.endswith(".seq.nrrd"):
            rec = io.read_sequence(path)
            stem = name[: -len(".seq.nrrd")]
            side = Path(io.sidecar_path(path))
            if rec.frames is None:
                raise _fail(side, "a labelled recording needs a sidecar with one label object per frame")
            for k, (vol, frame) in enumerate(zip(rec.volumes, rec.frames)):
                where = f"{side} frame {k}"
                inst, tgt, fov = parse_labels(frame, where)
                out.append(LabelledVolume(f"{stem}[{k}]", vol, inst, tgt, fov, frame))
        elif name.endswith(".nrrd"):
            stem = name[: -len(".nrrd")]
            side = path.with_name(stem + ".json")
            if not side.is_file():
                raise _fail(side, f"missing: {name} needs a label sidecar {side.name}")
            obj = _read_json(side)
            inst, tgt, fov = parse_labels(obj, os.fspath(side))
            out.append(LabelledVolume(stem, io.read_volume(path), inst, tgt, fov, obj))
    if not out:
        raise LabelError(f"{folder}: no labelled volumes (.nrrd with a .json sidecar, or .seq.nrrd)")
    return out
