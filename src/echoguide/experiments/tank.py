"""The chapter 3 water-tank study (thesis sections 3.2.5-3.2.6, Figs. 3.6-3.8), on simulated volumes.

Five instrument materials (Table 3.2) and the anchor driver with passive
markers are imaged with the Fig. 3.5 protocol (:func:`echoguide.sim.tank_protocol`:
``phi_instr`` 0-60 degrees about the probe's y axis, five stage positions per
angle). Every volume is searched from scratch with
:meth:`echoguide.track.InstrumentTracker.detect` (the thesis' initial
full-volume detection, one image per stage position) and, on the same volume,
with the RANSAC peer :func:`echoguide.track.ransac.ransac_line`.

Recorded per trial: whether the instrument was found, the measured
``|phi|`` of the found axis, the (undirected) axis angle error, the tip error
and, for the anchor driver, the roll error and the marker error. A trial the
tracker reports ``"lost"`` counts as not detected, with NaN errors (the
thesis' "unable to find"); JSON writes those NaN as ``null``.

Quick start::

    from echoguide.experiments.tank import run_tank_experiment
    result = run_tank_experiment("out/tank", quick=True)
    print(result.summary_text())

Outputs (in ``out_dir``, each written atomically): ``tank.json`` (records,
summary, the thesis' figures), ``tank.md`` (the side-by-side table),
``fig3_6_materials.png``, ``fig3_7_anchor_angle.png``, ``fig3_8_anchor_tip.png``.
The figures need matplotlib (``pip install matplotlib``).

Simulation set-up: one :class:`~echoguide.sim.TankScene` per instrument (the
same tank, i.e. the same ``seed`` and speckle field, for all instruments, as
in the thesis where all rods were imaged in one tank); the stage pose steps
through the protocol, and each volume gets its own frame index, hence its
own electronic noise. Conventions: mm and radians inside; degrees only in
the records, reports and figures (names end in ``_deg``).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import importlib.util
import json
import logging
import math
import numbers
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from echoguide import geometry
from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, write_bytes_atomic
from echoguide.io import write_json_atomic
from echoguide.sim import Instrument, TankScene, TankTrial, tank_protocol
from echoguide.track import InstrumentModel, InstrumentPose, InstrumentTracker

logger = logging.getLogger(__name__)

__all__ = [
    "TABLE_3_2_DIAMETERS_MM", "MATERIAL_LABELS", "ANCHOR_DRIVER", "TRACKED_MAX_ERROR_DEG",
    "MARKER_MISID_MM", "TIP_MISID_MM", "TankTrialRecord", "TankExperimentResult",
    "load_thesis_figures", "run_tank_experiment",
]

TABLE_3_2_DIAMETERS_MM: dict[str, float] = {
    "bare_steel": 5.2,
    "tape_steel": 5.2,
    "acrylic_steel": 5.2,
    "acetyl": 6.3,
    "wood": 6.3,
}
"""Table 3.2: material -> outer diameter (mm). The steel tubes are 4.4 mm inside."""

MATERIAL_LABELS: dict[str, str] = {
    "bare_steel": "stainless steel (bare)",
    "tape_steel": "stainless steel, tape coated",
    "acrylic_steel": "stainless steel, acrylic coated",
    "acetyl": "acetyl",
    "wood": "wood",
    "anchor_driver": "anchor driver (PTFE, passive markers)",
}

ANCHOR_DRIVER = "anchor_driver"
"""Instrument name of the anchor driver in the records."""

TRACKED_MAX_ERROR_DEG = 2.0
"""An angle counts as tracked when every trial at it is found and the mean angle error is at most this."""

MARKER_MISID_MM = 1.5
"""An accepted marker triple farther than this (any marker) from the true markers is misidentified."""

TIP_MISID_MM = 5.0
"""A tip error above this counts as a marker misidentification (the thesis' 8 trials over 5 mm)."""

_FIGURE_ORDER = ("acetyl", "wood", "acrylic_steel", "tape_steel", "bare_steel")  # Fig. 3.6 (a)-(d), then bare
_PANEL = {"acetyl": "(a) ", "wood": "(b) ", "acrylic_steel": "(c) ", "tape_steel": "(d) "}  # Fig. 3.6 panels
_QUICK_PHIS_DEG = (0.0, 30.0, 60.0)
_QUICK_POSITIONS = 2
_QUICK_MATERIALS = ("tape_steel", "bare_steel")
_FULL_PHIS_DEG = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
_FULL_POSITIONS = 5
_FILES = {
    "json": "tank.json",
    "markdown": "tank.md",
    "fig3_6": "fig3_6_materials.png",
    "fig3_7": "fig3_7_anchor_angle.png",
    "fig3_8": "fig3_8_anchor_tip.png",
}


# --------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TankTrialRecord:
    """One volume of the tank study: truth, the tracker's answer and the RANSAC peer's.

    Angles are in degrees, distances in mm; NaN where not applicable or not
    detected (``null`` in JSON).

    Attributes
    ----------
    instrument : str
        Material name (Table 3.2) or ``"anchor_driver"``.
    material : str
        Surface material of the shaft (``"ptfe_steel"`` for the anchor driver).
    diameter_mm : float
    phi_deg : float
        True ``phi_instr`` of the trial (tilt about the probe's y axis).
    position_index : int
        Stage position 0-4 (0: tip at the centre of the field).
    volume_index : int
        Running number of the volume in the run (its frame index / noise seed).
    detected : bool
        The tracker reported a pose (status other than ``"lost"``).
    status : str
        The tracker's status.
    measured_phi_deg : float
        ``|phi|`` of the found axis (:func:`echoguide.geometry.angles_from_direction`).
    angle_error_deg : float
        Undirected angle between the found and the true axis.
    tip_error_mm : float
        Distance of the found tip from the true tip.
    tip_source : str
        ``"markers"``, ``"extent"`` or ``"none"``.
    ncc, axis_score : float
        The tracker's cross-section NCC and ridge contrast (0 when lost).
    roll_error_deg : float
        Wrapped roll error (anchor driver with accepted markers only).
    marker_error_mm : float
        Largest distance of an accepted marker from its true position.
    misidentified : bool or None
        Anchor driver only: accepted markers more than :data:`MARKER_MISID_MM`
        from the truth, or a tip error above :data:`TIP_MISID_MM`.
    detect_s : float
        Wall time of the tracker's full-volume detection.
    ransac_found : bool
    ransac_measured_phi_deg, ransac_angle_error_deg, ransac_tip_error_mm : float
        The RANSAC peer on the same volume. Its tip is the end of the bright
        leading surface, about one radius above the axis, so its tip error
        includes that offset.
    ransac_s : float
    """

    instrument: str
    material: str
    diameter_mm: float
    phi_deg: float
    position_index: int
    volume_index: int
    detected: bool
    status: str
    measured_phi_deg: float
    angle_error_deg: float
    tip_error_mm: float
    tip_source: str
    ncc: float
    axis_score: float
    roll_error_deg: float
    marker_error_mm: float
    misidentified: bool | None
    detect_s: float
    ransac_found: bool
    ransac_measured_phi_deg: float
    ransac_angle_error_deg: float
    ransac_tip_error_mm: float
    ransac_s: float

    def to_dict(self) -> dict:
        """JSON-able dict; NaN becomes None."""
        return {f.name: _json_value(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclasses.dataclass(frozen=True)
class TankExperimentResult:
    """What :func:`run_tank_experiment` measured and wrote.

    Attributes
    ----------
    summary : dict
        JSON-able summary (the ``"summary"`` object of ``tank.json``): per
        material and angle, the anchor driver's RMS figures, the RANSAC peer.
        Missing values are None.
    records : tuple of TankTrialRecord
        Every trial, in run order.
    paths : dict of str -> pathlib.Path
        Files written: ``"json"``, ``"markdown"``, ``"fig3_6"``, ``"fig3_7"``, ``"fig3_8"``.
    elapsed_s : float
        Wall time of the whole run (simulation, tracking, figures).
    """

    summary: dict
    records: tuple[TankTrialRecord, ...]
    paths: dict[str, Path]
    elapsed_s: float

    def summary_text(self) -> str:
        """A few lines for a terminal: detection range per material, anchor-driver RMS, RANSAC."""
        return _summary_text(self.summary)


def load_thesis_figures() -> dict:
    """The thesis' instrument-tracking figures (``echoguide/data/thesis_figures.json``).

    Returns
    -------
    dict
        The ``"instrument_tracking"`` section: ``material_limits_deg``,
        ``angle_rms_deg_anchor_driver``, ``tip_rms_mm_markers_found``,
        ``tip_error_over_5mm_trials``, ...
    """
    text = importlib.resources.files("echoguide").joinpath("data/thesis_figures.json").read_text("utf-8")
    return json.loads(text)["instrument_tracking"]


# --------------------------------------------------------------------------
# the experiment
# --------------------------------------------------------------------------

def run_tank_experiment(out_dir, *, quick: bool = False, seed: int = 0, progress: bool = True
                        ) -> TankExperimentResult:
    """Run the tank study and write its records, figures and report.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Output folder; created (with parents) if needed. Existing outputs of
        the same names are replaced.
    quick : bool, optional
        A short run for tests: phi 0, 30, 60 degrees at the first 2 stage
        positions, tape-coated and bare steel plus the anchor driver (18 volumes).
        Default: the full protocol, 5 materials x 7 angles x 5 positions plus
        the anchor driver (210 volumes).
    seed : int, optional
        Seed (>= 0) of the simulated tank and of the RANSAC peer.
    progress : bool, optional
        Show a tqdm progress bar on stderr.

    Returns
    -------
    TankExperimentResult

    Raises
    ------
    TypeError
        If an argument has the wrong type.
    ValueError
        If ``seed`` is negative or ``out_dir`` cannot be created or written.
    ModuleNotFoundError
        If matplotlib is not installed (checked before any simulation).
    """
    t_start = time.perf_counter()
    if not isinstance(quick, (bool, np.bool_)):
        raise TypeError(f"quick must be a bool, got {type(quick).__name__}")
    if not isinstance(progress, (bool, np.bool_)):
        raise TypeError(f"progress must be a bool, got {type(progress).__name__}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    out = prepare_out_dir(out_dir)
    if importlib.util.find_spec("matplotlib") is None:
        raise ModuleNotFoundError("the tank experiment's figures need matplotlib: pip install matplotlib")
    peer = importlib.util.find_spec("skimage") is not None
    if not peer:
        logger.warning("scikit-image is not installed: the RANSAC peer is skipped")

    thesis = load_thesis_figures()
    phis = _QUICK_PHIS_DEG if quick else _FULL_PHIS_DEG
    n_positions = _QUICK_POSITIONS if quick else _FULL_POSITIONS
    materials = _QUICK_MATERIALS if quick else tuple(TABLE_3_2_DIAMETERS_MM)
    instruments = [(m, Instrument(diameter_mm=TABLE_3_2_DIAMETERS_MM[m], material=m)) for m in materials]
    instruments.append((ANCHOR_DRIVER, Instrument.anchor_driver()))
    trials = tank_protocol(phis_deg=phis, n_positions=n_positions)

    records: list[TankTrialRecord] = []
    from tqdm import tqdm

    with tqdm(total=len(instruments) * len(trials), desc="tank", unit="vol", file=sys.stderr,
              disable=not progress, dynamic_ncols=True) as bar:
        for name, inst in instruments:
            bar.set_postfix_str(name)
            records.extend(_run_instrument(name, inst, trials, seed=int(seed), first_volume=len(records),
                                           peer=peer, on_volume=bar.update))
    records_t = tuple(records)
    summary = _summarize(records_t, phis=phis, n_positions=n_positions, quick=bool(quick), seed=int(seed),
                         thesis=thesis, peer=peer)

    paths = {key: out / fname for key, fname in _FILES.items()}
    write_bytes_atomic(paths["fig3_6"], _plot_materials(records_t, summary))
    write_bytes_atomic(paths["fig3_7"], _plot_anchor_angle(records_t, summary))
    write_bytes_atomic(paths["fig3_8"], _plot_anchor_tip(records_t, summary))
    elapsed = time.perf_counter() - t_start
    summary["elapsed_s"] = round(elapsed, 2)
    write_bytes_atomic(paths["markdown"], _markdown(summary).encode("utf-8"))
    write_json_atomic(paths["json"], {
        "experiment": "tank",
        "notes": ("Thesis sections 3.2.5-3.2.6, Figs. 3.6-3.8, on simulated volumes. Angles in degrees, "
                  "distances in mm; null = NaN (not detected / not applicable)."),
        "summary": summary,
        "thesis": thesis,
        "trials": [r.to_dict() for r in records_t],
    })
    logger.info("tank experiment: %d volumes in %.1f s -> %s", len(records_t), elapsed, out)
    return TankExperimentResult(summary, records_t, paths, elapsed)




def _run_instrument(name: str, inst: Instrument, trials: Sequence[TankTrial], *, seed: int, first_volume: int,
                    peer: bool, on_volume) -> list[TankTrialRecord]:
    """Image ``inst`` at every stage pose of ``trials`` in one tank; one record per trial."""
    # The stage holds trial n during t in [n, n + 1) s; simulate at t = n.
    scene = TankScene(inst, lambda t_s: trials[min(int(math.floor(t_s + 1e-9)), len(trials) - 1)].pose, seed=seed)
    tracker = InstrumentTracker(InstrumentModel.from_instrument(inst))
    out = []
    for n, trial in enumerate(trials):
        vol_index = first_volume + n
        sim = scene.simulate(float(n), vol_index)
        t0 = time.perf_counter()
        pose = tracker.detect(sim.volume)
        detect_s = time.perf_counter() - t0
        rfields = _ransac_fields(sim, seed) if peer else _NO_RANSAC
        out.append(_record(name, inst, trial, vol_index, sim.truth, pose, detect_s, rfields))
        on_volume(1)
    return out


_NO_RANSAC = dict(ransac_found=False, ransac_measured_phi_deg=math.nan, ransac_angle_error_deg=math.nan,
                  ransac_tip_error_mm=math.nan, ransac_s=math.nan)


def _ransac_fields(sim, seed: int) -> dict:
    from echoguide.track.ransac import ransac_line

    t0 = time.perf_counter()
    line = ransac_line(sim.volume, seed=seed)
    elapsed = time.perf_counter() - t0
    if line is None:
        return dict(_NO_RANSAC, ransac_s=elapsed)
    truth = sim.truth
    return dict(ransac_found=True,
                ransac_measured_phi_deg=_abs_phi_deg(line.direction),
                ransac_angle_error_deg=math.degrees(float(geometry.line_angle_rad(line.direction,
                                                                                  truth.instrument_direction))),
                ransac_tip_error_mm=float(np.linalg.norm(line.tip_mm - truth.instrument_tip_mm)),
                ransac_s=elapsed)


def _abs_phi_deg(direction) -> float:
    return abs(math.degrees(float(geometry.angles_from_direction(direction)[1])))


def _record(name, inst, trial, vol_index, truth, pose: InstrumentPose, detect_s, rfields) -> TankTrialRecord:
    nan = math.nan
    measured = angle_err = tip_err = roll_err = marker_err = nan
    misid = None
    if pose.found:
        measured = _abs_phi_deg(pose.direction)
        angle_err = math.degrees(float(geometry.line_angle_rad(pose.direction, truth.instrument_direction)))
        tip_err = float(np.linalg.norm(pose.tip_mm - truth.instrument_tip_mm))
        if pose.roll_rad is not None and truth.instrument_roll_rad is not None:
            d = (pose.roll_rad - truth.instrument_roll_rad + math.pi) % (2.0 * math.pi) - math.pi
            roll_err = math.degrees(d)
        if pose.markers is not None and truth.instrument_markers_mm is not None:
            marker_err = float(np.max(np.linalg.norm(np.asarray(pose.markers) - truth.instrument_markers_mm,
                                                     axis=1)))
    if inst.markers is not None:
        misid = bool(pose.found and ((math.isfinite(marker_err) and marker_err > MARKER_MISID_MM)
                                     or tip_err > TIP_MISID_MM))
    return TankTrialRecord(
        instrument=name, material=inst.material, diameter_mm=float(inst.diameter_mm), phi_deg=float(trial.phi_deg),
        position_index=int(trial.position_index), volume_index=int(vol_index), detected=bool(pose.found),
        status=str(pose.status), measured_phi_deg=measured, angle_error_deg=angle_err, tip_error_mm=tip_err,
        tip_source=str(pose.tip_source), ncc=float(pose.ncc), axis_score=float(pose.axis_score),
        roll_error_deg=roll_err, marker_error_mm=marker_err, misidentified=misid, detect_s=float(detect_s),
        **rfields)


# --------------------------------------------------------------------------
# summary
# --------------------------------------------------------------------------

def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _finite(values) -> np.ndarray:
    a = np.asarray(list(values), dtype=float)
    return a[np.isfinite(a)]


def _mean(a: np.ndarray):
    return None if a.size == 0 else float(np.mean(a))


def _sd(a: np.ndarray):
    if a.size == 0:
        return None
    return 0.0 if a.size == 1 else float(np.std(a, ddof=1))


def _rms(a: np.ndarray):
    return None if a.size == 0 else float(np.sqrt(np.mean(a * a)))


def _rounded(x, nd=3):
    return None if x is None else round(float(x), nd)


def _phi_key(phi: float) -> str:
    return f"{phi:g}"


def _by_phi(recs: Sequence[TankTrialRecord]) -> dict:
    out = {}
    for phi in sorted({r.phi_deg for r in recs}):
        rs = [r for r in recs if r.phi_deg == phi]
        n_found = sum(r.detected for r in rs)
        err = _finite(r.angle_error_deg for r in rs)
        meas = _finite(r.measured_phi_deg for r in rs)
        tip = _finite(r.tip_error_mm for r in rs)
        r_err = _finite(r.ransac_angle_error_deg for r in rs)
        r_meas = _finite(r.ransac_measured_phi_deg for r in rs)
        out[_phi_key(phi)] = {
            "phi_deg": phi,
            "n_trials": len(rs),
            "n_detected": int(n_found),
            "detection_rate": round(n_found / len(rs), 3),
            "angle_error_mean_deg": _rounded(_mean(err)),
            "angle_error_sd_deg": _rounded(_sd(err)),
            "angle_error_max_deg": _rounded(None if err.size == 0 else float(err.max())),
            "measured_phi_mean_deg": _rounded(_mean(meas)),
            "measured_phi_sd_deg": _rounded(_sd(meas)),
            "tip_error_mean_mm": _rounded(_mean(tip)),
            "ransac_n_found": int(sum(r.ransac_found for r in rs)),
            "ransac_angle_error_mean_deg": _rounded(_mean(r_err)),
            "ransac_angle_error_sd_deg": _rounded(_sd(r_err)),
            "ransac_measured_phi_mean_deg": _rounded(_mean(r_meas)),
            "ransac_measured_phi_sd_deg": _rounded(_sd(r_meas)),
        }
    return out


def _tracked_phis(by_phi: dict, *, ransac: bool = False) -> list[float]:
    """Angles where every trial was found and the mean angle error is within TRACKED_MAX_ERROR_DEG."""
    out = []
    for s in by_phi.values():
        found = s["ransac_n_found"] if ransac else s["n_detected"]
        mean = s["ransac_angle_error_mean_deg"] if ransac else s["angle_error_mean_deg"]
        if found == s["n_trials"] and mean is not None and mean <= TRACKED_MAX_ERROR_DEG:
            out.append(s["phi_deg"])
    return out


def _contiguous_limit(tracked: Sequence[float], phis: Sequence[float]):
    """Largest phi such that every protocol angle from the first up to it is tracked (None if the first is not)."""
    limit = None
    for phi in sorted(phis):
        if phi not in tracked:
            break
        limit = phi
    return limit


def _summarize(records, *, phis, n_positions, quick, seed, thesis, peer) -> dict:
    limits = thesis["material_limits_deg"]
    materials = {}
    for name in dict.fromkeys(r.instrument for r in records):
        if name == ANCHOR_DRIVER:
            continue
        recs = [r for r in records if r.instrument == name]
        by_phi = _by_phi(recs)
        tracked = _tracked_phis(by_phi)
        r_tracked = _tracked_phis(by_phi, ransac=True) if peer else []
        materials[name] = {
            "label": MATERIAL_LABELS.get(name, name),
            "diameter_mm": recs[0].diameter_mm,
            "in_thesis_figure": name in limits,
            "thesis_limit_deg": limits.get(name),
            "n_trials": len(recs),
            "n_detected": int(sum(r.detected for r in recs)),
            "tracked_phis_deg": tracked,
            "tracked_limit_deg": _contiguous_limit(tracked, phis),
            "ransac_tracked_phis_deg": r_tracked,
            "ransac_tracked_limit_deg": _contiguous_limit(r_tracked, phis) if peer else None,
            "mean_detect_s": _rounded(_mean(_finite(r.detect_s for r in recs))),
            "by_phi": by_phi,
        }
    anchor = [r for r in records if r.instrument == ANCHOR_DRIVER]
    return {
        "quick": quick,
        "seed": seed,
        "phis_deg": [float(p) for p in phis],
        "n_positions": n_positions,
        "n_volumes": len(records),
        "criteria": {
            "tracked_max_mean_angle_error_deg": TRACKED_MAX_ERROR_DEG,
            "tracked_requires_all_positions_found": True,
            "misidentified_marker_error_mm": MARKER_MISID_MM,
            "misidentified_tip_error_mm": TIP_MISID_MM,
        },
        "ransac_available": peer,
        "materials": materials,
        "anchor_driver": _anchor_summary(anchor, peer) if anchor else None,
    }


def _anchor_summary(recs: Sequence[TankTrialRecord], peer: bool) -> dict:
    found = [r for r in recs if r.detected]
    good = [r for r in found if r.tip_source == "markers" and not r.misidentified]
    sources = {}
    for r in recs:
        sources[r.tip_source] = sources.get(r.tip_source, 0) + 1
    out = {
        "label": MATERIAL_LABELS[ANCHOR_DRIVER],
        "diameter_mm": recs[0].diameter_mm,
        "n_trials": len(recs),
        "n_detected": len(found),
        "n_lost": len(recs) - len(found),
        "rms_angle_error_deg": _rounded(_rms(_finite(r.angle_error_deg for r in found))),
        "max_angle_error_deg": _rounded(max((r.angle_error_deg for r in found), default=None)),
        "rms_phi_error_deg": _rounded(_rms(_finite(r.measured_phi_deg - r.phi_deg for r in found))),
        "rms_tip_error_mm": _rounded(_rms(_finite(r.tip_error_mm for r in good))),
        "n_markers_correct": len(good),
        "rms_tip_error_all_mm": _rounded(_rms(_finite(r.tip_error_mm for r in found))),
        "misidentified_markers": int(sum(bool(r.misidentified) for r in recs)),
        "tip_error_over_5mm": int(sum(r.tip_error_mm > TIP_MISID_MM for r in found)),
        "markers_not_accepted": int(sum(r.tip_source != "markers" for r in found)),
        "rms_roll_error_deg": _rounded(_rms(_finite(r.roll_error_deg for r in found))),
        "tip_sources": sources,
        "mean_detect_s": _rounded(_mean(_finite(r.detect_s for r in recs))),
        "by_phi": _by_phi(recs),
    }
    if peer:
        r_found = [r for r in recs if r.ransac_found]
        out["ransac"] = {
            "n_found": len(r_found),
            "rms_angle_error_deg": _rounded(_rms(_finite(r.ransac_angle_error_deg for r in r_found))),
            "rms_tip_error_mm": _rounded(_rms(_finite(r.ransac_tip_error_mm for r in r_found))),
            "tip_error_over_5mm": int(sum(r.ransac_tip_error_mm > TIP_MISID_MM for r in r_found)),
            "mean_s": _rounded(_mean(_finite(r.ransac_s for r in recs))),
        }
    return out


# --------------------------------------------------------------------------
# text
# --------------------------------------------------------------------------

def _fmt(x, nd=2, unit=""):
    return "n/a" if x is None else f"{x:.{nd}f}{unit}"


def _range_text(limit, tracked) -> str:
    if not tracked:
        return "none"
    if limit is None:
        return "not at 0°; only at " + ", ".join(f"{p:g}°" for p in tracked)
    text = f"{tracked[0]:g}° only" if limit == tracked[0] else f"{tracked[0]:g}–{limit:g}°"
    extra = [p for p in tracked if p > limit]
    if extra:
        text += " (also " + ", ".join(f"{p:g}°" for p in extra) + ")"
    return text


def _summary_text(summary: dict) -> str:
    lines = [f"tank experiment ({'quick' if summary['quick'] else 'full'}, seed {summary['seed']}, "
             f"{summary['n_volumes']} volumes, {_fmt(summary.get('elapsed_s'), 1)} s)"]
    for name, m in summary["materials"].items():
        thesis = "not in the thesis figure" if m["thesis_limit_deg"] is None else f"thesis {m['thesis_limit_deg']}°"
        peer = (f"; RANSAC {_range_text(m['ransac_tracked_limit_deg'], m['ransac_tracked_phis_deg'])}"
                if summary["ransac_available"] else "")
        lines.append(f"  {name:14s} tracked within {TRACKED_MAX_ERROR_DEG:g}°: "
                     f"{_range_text(m['tracked_limit_deg'], m['tracked_phis_deg'])} ({thesis}); "
                     f"found {m['n_detected']}/{m['n_trials']}{peer}")
    a = summary["anchor_driver"]
    if a is not None:
        lines.append(f"  anchor driver: RMS angle {_fmt(a['rms_angle_error_deg'])}° (thesis 1.07°), "
                     f"RMS tip {_fmt(a['rms_tip_error_mm'])} mm (thesis 1.8 mm), misidentified "
                     f"{a['misidentified_markers']}/{a['n_trials']} (thesis 8 over 5 mm), lost {a['n_lost']}, "
                     f"RMS roll {_fmt(a['rms_roll_error_deg'])}°")
        if "ransac" in a:
            r = a["ransac"]
            lines.append(f"  anchor driver, RANSAC peer: RMS angle {_fmt(r['rms_angle_error_deg'])}°, "
                         f"RMS tip {_fmt(r['rms_tip_error_mm'])} mm, tip > 5 mm {r['tip_error_over_5mm']}/"
                         f"{a['n_trials']}")
    return "\n".join(lines)


def _markdown(summary: dict) -> str:
    peer = summary["ransac_available"]
    mode = "quick" if summary["quick"] else "full"
    phis = summary["phis_deg"]
    lines = [
        "# Tank experiment: instrument tracking in a water tank (thesis §3.2.5–3.2.6, Figs. 3.6–3.8)",
        "",
        f"Simulated volumes ({mode} run, seed {summary['seed']}): φ_instr = "
        f"{', '.join(f'{p:g}' for p in phis)}°, {summary['n_positions']} positions per angle, "
        f"{summary['n_volumes']} volumes, {_fmt(summary.get('elapsed_s'), 1)} s. Each volume is searched from "
        "scratch (full-volume detection). A trial the tracker reports lost counts as not found.",
        "",
        "## Instrument axis by material (Fig. 3.6)",
        "",
        f"An angle counts as tracked when all positions are found and the mean axis error is at most "
        f"{TRACKED_MAX_ERROR_DEG:g}°; the range is contiguous from 0°. The thesis limits are the angles above "
        "which its estimates deteriorated (acetyl: above 45°, on a 10° grid that is up to 40°).",
        "",
        "| Material | Diameter (mm) | φ tracked within 2° (this run) | Thesis limit | Found | "
        + ("RANSAC peer within 2° |" if peer else ""),
        "|---|---|---|---|---|" + ("---|" if peer else ""),
    ]
    for name in _FIGURE_ORDER:
        m = summary["materials"].get(name)
        if m is None:
            continue
        thesis = ("not in the thesis figure (bare steel was tested, Table 3.2, but not plotted in Fig. 3.6)"
                  if m["thesis_limit_deg"] is None else f"0–{m['thesis_limit_deg']:g}°")
        row = (f"| {m['label']} | {m['diameter_mm']:g} | {_range_text(m['tracked_limit_deg'], m['tracked_phis_deg'])}"
               f" | {thesis} | {m['n_detected']}/{m['n_trials']} |")
        if peer:
            row += f" {_range_text(m['ransac_tracked_limit_deg'], m['ransac_tracked_phis_deg'])} |"
        lines.append(row)
    lines += [
        "",
        "Thesis: tape-coated steel within 0.5° mean (sd 1°) for φ 0–50°, errors over 20° beyond.",
        "",
        "Axis error per angle, mean ± sd in degrees (found / trials); RANSAC peer mean below:",
        "",
        "| Material | " + " | ".join(f"φ {p:g}°" for p in phis) + " |",
        "|---|" + "---|" * len(phis),
    ]
    for name in _FIGURE_ORDER:
        m = summary["materials"].get(name)
        if m is None:
            continue
        cells, rcells = [], []
        for p in phis:
            s = m["by_phi"][_phi_key(p)]
            if s["angle_error_mean_deg"] is None:
                cells.append(f"lost ({s['n_detected']}/{s['n_trials']})")
            else:
                cells.append(f"{s['angle_error_mean_deg']:.2f} ± {s['angle_error_sd_deg']:.2f} "
                             f"({s['n_detected']}/{s['n_trials']})")
            rcells.append(_fmt(s["ransac_angle_error_mean_deg"], 1))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if peer:
            lines.append(f"| {name}, RANSAC | " + " | ".join(rcells) + " |")
    a = summary["anchor_driver"]
    if a is not None:
        r = a.get("ransac") or {}
        lines += [
            "",
            "## Anchor driver with passive markers (Figs. 3.7, 3.8)",
            "",
            f"{a['n_trials']} trials, {a['n_detected']} found. Misidentified: accepted markers more than "
            f"{MARKER_MISID_MM:g} mm from the true markers, or a tip error above {TIP_MISID_MM:g} mm.",
            "",
            "| Quantity | This run | Thesis | " + ("RANSAC peer |" if peer else ""),
            "|---|---|---|" + ("---|" if peer else ""),
            f"| RMS axis angle error | {_fmt(a['rms_angle_error_deg'])}° | 1.07° | "
            + (f"{_fmt(r.get('rms_angle_error_deg'))}° |" if peer else ""),
            f"| RMS tip error, markers correctly identified | {_fmt(a['rms_tip_error_mm'])} mm "
            f"({a['n_markers_correct']} trials) | 1.8 mm | "
            + (f"{_fmt(r.get('rms_tip_error_mm'))} mm (all found; tip on the leading surface) |" if peer else ""),
            f"| RMS tip error, all found trials | {_fmt(a['rms_tip_error_all_mm'])} mm | – | "
            + ("|" if peer else ""),
            f"| Trials with misidentified markers | {a['misidentified_markers']} of {a['n_trials']} | "
            f"8 of 35 (tip error > 5 mm) | " + ("– |" if peer else ""),
            f"| Trials with tip error > 5 mm | {a['tip_error_over_5mm']} | 8 | "
            + (f"{r.get('tip_error_over_5mm', 'n/a')} |" if peer else ""),
            f"| Trials lost / markers not accepted | {a['n_lost']} / {a['markers_not_accepted']} | – | "
            + ("|" if peer else ""),
            f"| RMS roll error | {_fmt(a['rms_roll_error_deg'])}° | not reported | " + ("– |" if peer else ""),
        ]
    if not peer:
        lines += ["", "The RANSAC peer was skipped: scikit-image is not installed."]
    lines += [
        "",
        "Figures: `fig3_6_materials.png`, `fig3_7_anchor_angle.png`, `fig3_8_anchor_tip.png`; "
        "records: `tank.json`.",
        "",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------
# figures (matplotlib without pyplot: no global state)
# --------------------------------------------------------------------------





def _plot_materials(records, summary) -> bytes:
    names = [n for n in _FIGURE_ORDER if n in summary["materials"]]
    ncols = min(3, len(names))
    nrows = math.ceil(len(names) / ncols)
    fig = new_figure(4.2 * ncols, 3.4 * nrows + 0.4)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    ylo, yhi = 0.03, 120.0
    peer = summary["ransac_available"]
    for ax, name in zip(axes.flat, names, strict=False):  # spare axes stay empty
        m = summary["materials"][name]
        rows = list(m["by_phi"].values())
        phi = np.array([s["phi_deg"] for s in rows])
        mean = np.array([np.nan if s["angle_error_mean_deg"] is None else s["angle_error_mean_deg"] for s in rows])
        sd = np.array([np.nan if s["angle_error_sd_deg"] is None else s["angle_error_sd_deg"] for s in rows])
        ok = np.isfinite(mean)
        shown = np.clip(mean, ylo, None)
        lower = np.clip(shown - np.maximum(shown - sd, ylo), 0, None)
        ax.errorbar(phi[ok], shown[ok], yerr=[lower[ok], sd[ok]], fmt="o-", color="C0", capsize=3,
                    label="Radon tracker (mean ± sd)")
        for p, s in zip(phi, rows, strict=True):
            if s["n_detected"] < s["n_trials"]:
                y = ylo * 1.6 if s["n_detected"] == 0 else shown[phi == p][0] * 1.8
                ax.annotate(f"{s['n_detected']}/{s['n_trials']}", (p, y), ha="center", fontsize=8, color="C3")
        lost = np.array([s["n_detected"] == 0 for s in rows])
        if lost.any():
            ax.plot(phi[lost], np.full(lost.sum(), ylo * 1.15), "x", color="C3", ms=8, mew=2,
                    label="not found (found/trials)")
        if peer:
            rmean = np.array([np.nan if s["ransac_angle_error_mean_deg"] is None else s["ransac_angle_error_mean_deg"]
                              for s in rows])
            ax.plot(phi, np.clip(rmean, ylo, None), "s--", color="0.55", ms=4, lw=1, label="RANSAC peer (mean)")
        ax.axhline(TRACKED_MAX_ERROR_DEG, color="k", ls=":", lw=1, label=f"{TRACKED_MAX_ERROR_DEG:g}° criterion")
        if m["thesis_limit_deg"] is not None:
            ax.axvline(m["thesis_limit_deg"], color="C2", ls="-.", lw=1.2, label="thesis limit (tracked up to)")
            title = f"{_PANEL.get(name, '')}{m['label']} ({m['diameter_mm']:g} mm)"
        else:
            title = f"{m['label']} ({m['diameter_mm']:g} mm)\nnot in the thesis' Fig. 3.6"
        ax.set_title(title, fontsize=10)
        ax.set_yscale("log")
        ax.set_ylim(ylo, yhi)
        ax.set_xlim(min(phi) - 5, max(phi) + 5)
        ax.set_xticks(phi)
        ax.set_xlabel("true φ_instr (deg)")
        ax.set_ylabel("axis angle error (deg)")
        ax.grid(True, which="major", alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.set_axis_off()
    handles = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    labels = list(handles)
    if len(names) < nrows * ncols:
        axes.flat[-1].legend([handles[k] for k in labels], labels, loc="center", fontsize=9)
    else:
        fig.legend([handles[k] for k in labels], labels, loc="outside lower center", ncols=min(5, len(labels)),
                   fontsize=8)
    fig.suptitle(f"Fig. 3.6 (simulated): axis error vs φ_instr by material, "
                 f"{summary['n_positions']} positions per angle", fontsize=11)
    return png_bytes(fig)


def _anchor_rows(summary):
    a = summary["anchor_driver"]
    rows = list(a["by_phi"].values()) if a else []
    return a, rows


def _plot_anchor_angle(records, summary) -> bytes:
    fig = new_figure(5.6, 5.4)
    ax = fig.subplots()
    a, rows = _anchor_rows(summary)
    phis = np.array(summary["phis_deg"])
    lo, hi = min(phis) - 5, max(phis) + 5
    ax.plot([lo, hi], [lo, hi], color="k", lw=1, ls="--", label="identity (measured = true)")
    if rows:
        phi = np.array([s["phi_deg"] for s in rows])
        mean = np.array([np.nan if s["measured_phi_mean_deg"] is None else s["measured_phi_mean_deg"] for s in rows])
        sd = np.array([np.nan if s["measured_phi_sd_deg"] is None else s["measured_phi_sd_deg"] for s in rows])
        ax.errorbar(phi, mean, yerr=sd, fmt="o", color="C0", capsize=4, ms=6,
                    label=f"Radon tracker, mean ± sd (RMS axis error {_fmt(a['rms_angle_error_deg'])}°)")
        if summary["ransac_available"]:
            rm = np.array([np.nan if s["ransac_measured_phi_mean_deg"] is None else s["ransac_measured_phi_mean_deg"]
                           for s in rows])
            rsd = np.array([np.nan if s["ransac_measured_phi_sd_deg"] is None else s["ransac_measured_phi_sd_deg"]
                            for s in rows])
            rr = a.get("ransac", {}).get("rms_angle_error_deg")
            ax.errorbar(phi + 1.2, rm, yerr=rsd, fmt="s", color="0.5", capsize=3, ms=4,
                        label=f"RANSAC peer, mean ± sd (RMS axis error {_fmt(rr)}°)")
        for p, s in zip(phi, rows, strict=True):
            if s["n_detected"] < s["n_trials"]:
                ax.annotate(f"found {s['n_detected']}/{s['n_trials']}", (p, p - 6), ha="center", fontsize=8,
                            color="C3")
    ax.plot([], [], " ", label="thesis: RMS 1.07° over all trials")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xticks(phis)
    ax.set_yticks(phis)
    ax.set_aspect("equal")
    ax.set_xlabel("true φ_instr (deg)")
    ax.set_ylabel("measured |φ| of the tracked axis (deg)")
    ax.set_title(f"Fig. 3.7 (simulated): anchor driver orientation,\n"
                 f"{summary['n_positions']} positions per angle", fontsize=11)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return png_bytes(fig)


def _plot_anchor_tip(records, summary) -> bytes:
    fig = new_figure(7.0, 5.6)
    ax = fig.subplots()
    recs = [r for r in records if r.instrument == ANCHOR_DRIVER]
    phis = np.array(summary["phis_deg"])
    n_pos = summary["n_positions"]
    markers = "oDs^v"
    tip = np.array([r.tip_error_mm for r in recs]) if recs else np.zeros(0)
    finite = tip[np.isfinite(tip)]
    top = max(6.0, 1.15 * float(finite.max())) if finite.size else 6.0
    for pos in range(n_pos):
        rs = [r for r in recs if r.position_index == pos]
        if not rs:
            continue
        x = np.array([r.phi_deg for r in rs]) + (pos - (n_pos - 1) / 2) * 1.2
        y = np.array([r.tip_error_mm for r in rs])
        misid = np.array([bool(r.misidentified) for r in rs])
        label = _position_label(pos)
        color = _POSITION_COLORS[pos % len(_POSITION_COLORS)]  # red is kept for misidentifications
        ax.plot(x[~misid], y[~misid], markers[pos % len(markers)], color=color, ms=6, label=label, ls="none")
        if misid.any():
            ax.plot(x[misid], y[misid], markers[pos % len(markers)], color="C3", mfc="none", ms=9, mew=2, ls="none")
        lost = ~np.isfinite(y)
        if lost.any():
            ax.plot(x[lost], np.full(lost.sum(), 0.03 * top), "x", color="C3", ms=8, mew=2, ls="none")
    ax.plot([], [], "o", color="C3", mfc="none", ms=9, mew=2, ls="none", label="misidentified markers")
    if any(not r.detected for r in recs):
        ax.plot([], [], "x", color="C3", ms=8, mew=2, ls="none", label="not found")
    ax.axhline(1.8, color="C2", ls="-.", lw=1.2, label="thesis RMS, markers found (1.8 mm)")
    ax.axhline(TIP_MISID_MM, color="C3", ls=":", lw=1.2, label=f"{TIP_MISID_MM:g} mm (thesis: 8 trials above)")
    a = summary["anchor_driver"]
    if a is not None:
        ax.axhline(a["rms_tip_error_mm"] or 0.0, color="C0", ls="--", lw=1,
                   label=f"this run RMS, markers correct ({_fmt(a['rms_tip_error_mm'])} mm)")
    ax.set_xlim(min(phis) - 5, max(phis) + 5)
    ax.set_ylim(0, top)
    ax.set_xticks(phis)
    ax.set_xlabel("true φ_instr (deg)")
    ax.set_ylabel("tip position error (mm)")
    ax.set_title("Fig. 3.8 (simulated): anchor driver tip error per trial", fontsize=11)
    ax.grid(True, alpha=0.3)
    fig.legend(loc="outside lower center", ncols=3, fontsize=8)
    return png_bytes(fig)


_POSITION_COLORS = ("C0", "C1", "C2", "C4", "C9")


def _position_label(pos: int) -> str:
    """'centre' for position 0, else its tip offset from position 0 (e.g. 'x -10 mm'), read from the protocol."""
    if pos == 0:
        return "position 0 (centre)"
    trials = tank_protocol(phis_deg=(0.0,), n_positions=pos + 1)
    delta = trials[pos].pose.tip_mm - trials[0].pose.tip_mm
    axis = int(np.argmax(np.abs(delta)))
    return f"position {pos} ({'xyz'[axis]} {delta[axis]:+.0f} mm)"


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------
