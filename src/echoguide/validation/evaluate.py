"""Run echoguide's trackers, with default settings, on labelled volumes and measure their errors.

Per volume: the instrument tracker
``InstrumentTracker(InstrumentModel(diameter_mm=..., markers=...)).detect(volume)``
(the model from the volume's label; volumes without an instrument are run
with every instrument model of the set, and any pose found there is a false
pose), the target tracker ``TargetTracker().detect(volume, exclude=pose)``,
and the scikit-image RANSAC peer (:func:`echoguide.track.ransac.ransac_line`)
on the same volume, in the same run.

Errors (all in the volume's us frame):

- ``angle_deg``: angle between the found and the true axis (undirected lines);
- ``axis_offset_mm``: the largest distance from the true centreline of the
  found axis over one Radon segment (30 mm) from the found tip toward the
  handle, i.e. how far off the shaft the found line runs;
- ``tip_mm``: distance between the found and the true tip;
- ``roll_deg``: roll error where the label has a roll and the tracker found markers;
- ``target_mm``: distance between the found and the true X crossing.

The RANSAC peer fits the bright leading surface; its line is moved one
shaft radius away from the probe (as the tracker moves its own) before
its errors are taken, so the two are compared like for like.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.track import InstrumentModel, InstrumentTracker, TargetTracker
from echoguide.validation.labels import InstrumentLabel, LabelledVolume

__all__ = ["PoseErrors", "VolumeResult", "evaluate", "evaluate_volume", "summarize", "AXIS_SPAN_MM"]

#: span of the found axis (from its tip) over which the centreline offset is measured (mm)
AXIS_SPAN_MM = 30.0


@dataclass(frozen=True)
class PoseErrors:
    """Errors of one found instrument line against its label (None where not defined)."""

    angle_deg: float
    axis_offset_mm: float
    tip_mm: float
    roll_deg: float | None = None


@dataclass(frozen=True)
class VolumeResult:
    name: str
    field_of_view: str
    has_instrument: bool
    has_target: bool
    has_markers: bool
    instrument_found: bool
    instrument: PoseErrors | None
    tip_source: str
    ncc: float
    ransac: PoseErrors | None
    target_found: bool
    target_mm: float | None
    instrument_ms: float
    ransac_ms: float
    found_tip_mm: tuple | None = None
    found_direction: tuple | None = None
    ransac_tip_mm: tuple | None = None
    ransac_direction: tuple | None = None
    found_target_mm: tuple | None = None

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        for k in ("instrument", "ransac"):
            if out[k] is not None:
                out[k] = {f: getattr(out[k], f) for f in PoseErrors.__dataclass_fields__}
        return out


def _errors(label: InstrumentLabel, tip, direction, roll=None) -> PoseErrors:
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    angle = math.degrees(float(geometry.line_angle_rad(d, label.direction)))
    s = np.linspace(0.0, AXIS_SPAN_MM, 31)
    pts = np.asarray(tip, float)[None] + s[:, None] * d[None]
    rel = pts - label.tip_mm[None]
    perp = rel - (rel @ label.direction)[:, None] * label.direction[None]
    offset = float(np.max(np.linalg.norm(perp, axis=1)))
    tip_err = float(np.linalg.norm(np.asarray(tip, float) - label.tip_mm))
    roll_err = None
    if roll is not None and label.roll_rad is not None:
        roll_err = abs(math.degrees(math.remainder(roll - label.roll_rad, 2 * math.pi)))
    return PoseErrors(angle, offset, tip_err, roll_err)


def _models(volumes: list[LabelledVolume], gate: str = "adaptive") -> list[InstrumentModel]:
    """One default model per distinct (diameter, markers) of the set's instrument labels."""
    seen = {}
    for lv in volumes:
        if lv.instrument is not None:
            key = (lv.instrument.diameter_mm, lv.instrument.markers)
            seen.setdefault(key, InstrumentModel(diameter_mm=key[0], markers=key[1], gate=gate))
    return list(seen.values()) or [InstrumentModel(gate=gate)]


def _ransac(volume, label: InstrumentLabel | None):
    from echoguide.track.ransac import ransac_line

    t0 = time.perf_counter()
    r = ransac_line(volume, seed=0)
    ms = 1e3 * (time.perf_counter() - t0)
    if r is None or label is None:
        return None, ms, None
    # the bright leading surface -> the axis: one radius away from the probe, perpendicular to the line
    e1, _ = geometry.roll_reference(r.direction)
    tip = r.tip_mm - 0.5 * label.diameter_mm * e1
    return _errors(label, tip, r.direction), ms, (tuple(tip.tolist()), tuple(r.direction.tolist()))


def evaluate_volume(lv: LabelledVolume, models: list[InstrumentModel], *, ransac: bool = True,
                    gate: str = "adaptive", from_label: bool = True) -> VolumeResult:
    """Run the trackers (and the RANSAC peer) on one labelled volume; ``gate`` names the instrument
    tracker's NCC gate (``InstrumentModel.gate``: the default adaptive one, or the thesis' fixed template).

    ``from_label``: a volume with an instrument label is tracked with the model of its label's
    diameter and markers (``models`` only for volumes without one); False: always with ``models``.
    """
    lab = lv.instrument
    if lab is not None and from_label:
        models = [InstrumentModel(diameter_mm=lab.diameter_mm, markers=lab.markers, gate=gate)]
    pose, ms = None, 0.0
    for model in models:
        t0 = time.perf_counter()
        p = InstrumentTracker(model).detect(lv.volume)
        ms += 1e3 * (time.perf_counter() - t0)
        if p.found or pose is None:
            pose = p
        if p.found:
            break
    errs = _errors(lab, pose.tip_mm, pose.direction, pose.roll_rad) if (pose.found and lab is not None) else None
    r_err, r_ms, r_line = _ransac(lv.volume, lab) if ransac else (None, 0.0, None)
    tpose = TargetTracker().detect(lv.volume, exclude=pose if pose.found else None)
    t_err = None
    if tpose.found and lv.target is not None:
        t_err = float(np.linalg.norm(tpose.position_mm - lv.target.position_mm))
    return VolumeResult(
        name=lv.name, field_of_view=lv.geometry, has_instrument=lab is not None,
        has_target=lv.target is not None, has_markers=lab is not None and lab.markers is not None,
        instrument_found=bool(pose.found), instrument=errs, tip_source=pose.tip_source, ncc=float(pose.ncc),
        ransac=r_err, target_found=bool(tpose.found), target_mm=t_err, instrument_ms=ms, ransac_ms=r_ms,
        found_tip_mm=tuple(pose.tip_mm.tolist()) if pose.found else None,
        found_direction=tuple(pose.direction.tolist()) if pose.found else None,
        ransac_tip_mm=r_line[0] if r_line else None, ransac_direction=r_line[1] if r_line else None,
        found_target_mm=tuple(tpose.position_mm.tolist()) if tpose.found else None)


def evaluate(volumes: list[LabelledVolume], *, ransac: bool = True, progress: bool = False,
             gate: str = "adaptive", instrument=None) -> list[VolumeResult]:
    """:func:`evaluate_volume` on every volume (a progress bar on stderr with ``progress``).

    ``instrument``: an instrument description (:func:`echoguide.instruments.load_instrument`) that
    every volume is tracked with; None: each volume's labelled diameter and markers (volumes without
    an instrument with every model of the set).
    """
    import sys

    from tqdm import tqdm

    if instrument is None:
        models = _models(volumes, gate)
    else:
        models = [InstrumentModel.from_instrument(instrument, gate=gate)]
    return [evaluate_volume(lv, models, ransac=ransac, gate=gate, from_label=instrument is None)
            for lv in tqdm(volumes, desc="validate", unit="vol", disable=not progress, file=sys.stderr)]


def _rms(v):
    v = [x for x in v if x is not None]
    return round(float(np.sqrt(np.mean(np.square(v)))), 3) if v else None


def _max(v):
    v = [x for x in v if x is not None]
    return round(float(np.max(v)), 3) if v else None


def summarize(results: list[VolumeResult]) -> dict:
    """The set's figures (the ``physics_set`` object of ``bench track``), with the RANSAC peer's beside them."""
    inst = [r for r in results if r.has_instrument]
    found = [r for r in inst if r.instrument_found]
    marked = [r for r in found if r.has_markers]
    tgt = [r for r in results if r.has_target]
    peer = [r for r in inst if r.ransac is not None]
    return {
        "volumes": len(results),
        "instrument_volumes": len(inst),
        "detected_fraction": round(len(found) / len(inst), 3) if inst else None,
        "angle_rms_deg": _rms([r.instrument.angle_deg for r in found]),
        "angle_max_deg": _max([r.instrument.angle_deg for r in found]),
        "axis_offset_max_mm": _max([r.instrument.axis_offset_mm for r in found]),
        "tip_rms_mm": _rms([r.instrument.tip_mm for r in marked]),
        "tip_max_mm": _max([r.instrument.tip_mm for r in marked]),
        "tip_rms_mm_without_markers": _rms([r.instrument.tip_mm for r in found if not r.has_markers]),
        "roll_rms_deg": _rms([r.instrument.roll_deg for r in marked]),
        "markers_found_fraction": (round(sum(r.tip_source == "markers" for r in marked) /
                                         sum(r.has_markers for r in inst), 3) if any(r.has_markers for r in inst)
                                   else None),
        "no_instrument_volumes": sum(not r.has_instrument for r in results),
        "false_poses": sum(r.instrument_found for r in results if not r.has_instrument),
        "target_volumes": len(tgt),
        "target_detected_fraction": round(sum(r.target_found for r in tgt) / len(tgt), 3) if tgt else None,
        "target_rms_mm": _rms([r.target_mm for r in tgt if r.target_found]),
        "target_false_poses": sum(r.target_found for r in results if not r.has_target),
        "instrument_detect_ms_median": round(float(np.median([r.instrument_ms for r in results])), 1),
        "ransac": {
            "detected_fraction": round(len(peer) / len(inst), 3) if inst else None,
            "angle_rms_deg": _rms([r.ransac.angle_deg for r in peer]),
            "angle_max_deg": _max([r.ransac.angle_deg for r in peer]),
            "axis_offset_max_mm": _max([r.ransac.axis_offset_mm for r in peer]),
            "tip_rms_mm": _rms([r.ransac.tip_mm for r in peer if r.has_markers]),
            "false_poses": None,  # the peer has no gate: it returns a line on every volume
            "ms_median": round(float(np.median([r.ransac_ms for r in results])), 1) if results else None,
        },
    }


def summarize_by_field_of_view(results: list[VolumeResult]) -> dict:
    """:func:`summarize` for all volumes and for each field-of-view kind separately."""
    out = {"all": summarize(results)}
    for kind in sorted({r.field_of_view for r in results}):
        out[kind] = summarize([r for r in results if r.field_of_view == kind])
    return out
