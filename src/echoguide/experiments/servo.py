"""The chapter 4 servo experiment (thesis section 4.2, Figs. 4.6 and 4.7), in simulated time.

A simulated Phantom-like robot holds the anchor driver through a port and
keeps its tip at a constant offset from the X target, which a cam moves
left to right like PC1 of the mitral valve, at 20, 40 and 60 cycles per
minute. Both are tracked by the real trackers on simulated volumes; the
pipeline has the thesis' structure and latencies (:mod:`echoguide.pipeline`:
25 volumes/s, 30 ms imaging and transfer, 30 ms per tracker, 1 kHz PD loop
with kp = 0.22 N/mm, kd = 0.005 N/(mm/s)). Runs are in simulated time, so
the numbers are the same on every run and machine for a seed.

Measured per rate, over the steady state after registration and settling:

* ``rms_mm`` / ``max_mm``: 3-D distance between the true tip and the true
  target plus the offset (the thesis measured the target with a
  potentiometer and the tip with the robot's encoders);
* ``lag_ms``: delay of the tip's motion behind the target's along the cam
  axis, at the peak of their cross-correlation;
* ``target_rms_mm`` / ``target_max_mm``: tracked target against the true
  target at its volume's acquisition time (Fig. 4.6);
* ``registration_error_mm`` / ``registration_error_deg`` /
  ``registration_workspace_error_mm``: the largest error of the estimated
  ``robot_from_us`` at the field centre, in rotation, and over the workspace
  (20 mm around the target; :class:`echoguide.pipeline.ServoRun`);
* with an irregular rhythm (``variability`` or ``premature_beat_rate`` > 0),
  ``rhythm``: per-beat maximum and RMS errors and the recovery after each
  premature beat (:mod:`echoguide.experiments.rhythm` defines it).

The cam's stroke. The thesis does not give it. A cam following the full
PC1 of its human data (variance 21.75 mm^2) would travel 14.4 mm peak to
peak with peak speeds near 130 mm/s at 60 bpm; with the thesis' own 130 ms
lag that alone gives errors near 4.5 mm RMS and 10 mm maximum, three times
what the thesis measured (1.5 / 3.9 mm). Its figures are consistent only
with a smaller stroke: scaling our run linearly, its 60 bpm RMS implies
4.7 mm and its maximum 5.7 mm. We therefore default to
:data:`THESIS_CAM_STROKE_MM` = 5 mm, one number calibrated on the 60 bpm
figures; the 20 and 40 bpm results and all lags are then predictions.
``stroke_mm=14.4`` runs the full human amplitude.

Registration: ``"trajectory"`` (default,
:class:`~echoguide.robot.TrajectoryRegistrationFilter`: rotation from the
tip's motion and the shaft axis over an 8 s window, translation with a
linear drift, so neither the markers' roll bias nor a drifting probe biases
it) or ``"thesis"`` (:class:`~echoguide.robot.RegistrationFilter`, Eqs.
4.8-4.12; with a drifting probe it keeps each cluster's newest 25 samples).

The beating heart (``scene="heart"``, issue 18): the same loop on the
simulated heart of the demo (:func:`echoguide.sim.rigs.servo_heart_rig`): the
X fiducial on the mitral annulus moves the full human PC1 (14.4 mm peak to
peak, sharp systolic corners), the anchor driver enters through the atrial
wall, the tip is held 5 mm from the fiducial. The default controller there is
``"feedforward"`` (:mod:`echoguide.robot.feedforward`: the predictor's
trajectory through the robot's online-identified dynamics, the PD correcting
the residual); the ``"none"`` predictor has no trajectory to feed forward and
is the thesis' PD on the newest target, the baseline measured in the same
run. Per run the identified model is reported (``identified_model``), and
the EKG-aided predictor's learned systole law (``learned_systole_law``).
``plant`` runs a robot that is not the nominal one (mass scale, Coulomb
friction, extra command delay), the controller not told.

Outputs (``out_dir``, each written atomically): ``servo.json``,
``servo.md`` (side-by-side with the thesis), ``fig4_6_target.png``,
``fig4_7_servo.png``, with several predictors ``prediction.png`` and, with an
irregular rhythm, ``beats.png`` (per-beat maximum error, premature beats marked); on the heart
``heart_servo.png`` (per rate: tip against target and the error over time, every predictor).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from echoguide.experiments._output import new_figure, png_bytes, prepare_out_dir, thesis_figures, write_bytes_atomic
from echoguide.io import write_json_atomic

logger = logging.getLogger(__name__)

__all__ = ["REGISTRATIONS", "THESIS_CAM_STROKE_MM", "TIP_OFFSET_US_MM", "ServoExperimentResult",
           "make_registration", "run_servo_case", "run_servo_experiment"]

REGISTRATIONS = ("trajectory", "thesis")
"""Registration filters the experiment can run (see the module docstring)."""

THESIS_CAM_STROKE_MM = 5.0
"""Peak-to-peak cam travel implied by the thesis' 60 bpm figures (see the module docstring)."""

TIP_OFFSET_US_MM = (-4.0, 0.0, -5.0)
"""Desired tip position relative to the target (us frame): above it and 4 mm to the side of the
shaft, so that the shaft's acoustic shadow does not fall on the crossing of the strings."""

PREDICTOR_LEAD_S = 0.010
"""Look-ahead past "now" for predictors: the residual delay of the PD loop with velocity feed-forward
(the lag crosses zero between 10 and 15 ms in a sweep of 0, 10, 15 and 30 ms at 60 bpm, seed 0)."""

SETTLE_S = 3.0
"""Registration (about 0.4 s) and the robot's first approach are excluded from the figures."""


@dataclass(frozen=True)
class ServoCase:
    """One run: its figures and the logs the plots need (decimated to 200 Hz)."""

    predictor: str
    bpm: float
    metrics: dict
    t_s: np.ndarray = field(repr=False)
    target_mm: np.ndarray = field(repr=False)  # along the cam axis, robot frame, mean removed
    tip_mm: np.ndarray = field(repr=False)
    volume_t_s: np.ndarray = field(repr=False)
    tracked_mm: np.ndarray = field(repr=False)  # tracked target along the cam axis (us frame), NaN if lost
    true_mm: np.ndarray = field(repr=False)
    error_mm: np.ndarray | None = field(repr=False, default=None)  # 3-D tip error, same samples as t_s


@dataclass(frozen=True)
class ServoExperimentResult:
    """``figures[predictor][bpm]`` holds the metrics; ``paths`` the files written."""

    figures: dict
    settings: dict
    paths: dict
    cases: tuple = field(repr=False, default=())

    def summary_text(self) -> str:
        lines = []
        for pred, by in self.figures.items():
            for bpm, m in by.items():
                lines.append(f"{pred:>12s} {bpm:>4s} bpm: tip error RMS {m['rms_mm']:.2f} mm, max {m['max_mm']:.2f} mm, "
                             f"lag {m['lag_ms']:.0f} ms; target tracking RMS {m['target_rms_mm']:.2f} mm")
                if "rhythm" in m:
                    r = m["rhythm"]
                    lines.append(f"{'':>12s} {'':>4s}      {r['beats']} beats, {r['premature_beats']} premature, "
                                 f"envelope {_fmt(r['envelope_mm'])} mm, recovery within "
                                 f"{r['recovery_beats_max']} beats")
        return "\n".join(lines)


def make_registration(name: str, *, drifting: bool = False):
    """A fresh registration filter by name (:data:`REGISTRATIONS`); ``drifting``: the probe is not clamped."""
    from echoguide.robot import RegistrationFilter, TrajectoryRegistrationFilter

    if name == "trajectory":
        return TrajectoryRegistrationFilter()
    if name == "thesis":
        return RegistrationFilter(window=25 if drifting else None)
    raise ValueError(f"unknown registration {name!r}; choose from {REGISTRATIONS}")


SCENES = ("tank", "heart")
"""Scenes of the experiment: the thesis' cam-driven tank, or the simulated beating heart."""

CONTROLLERS = ("pd", "feedforward")
"""Controllers: "pd" the thesis' PD with velocity feed-forward; "feedforward" adds the identified
model's inverse dynamics on the predicted trajectory (:mod:`echoguide.robot.feedforward`)."""


def make_servo(kinematics, tip_offset_us_mm, *, predictor: str = "none", controller: str = "pd",
               lead_s: float | None = None, registration=None):
    """The :class:`~echoguide.robot.servo.UltrasoundServo` of the experiment for a predictor and controller name."""
    from echoguide.robot.servo import UltrasoundServo

    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose from {CONTROLLERS}")
    ctl = None
    default_lead = PREDICTOR_LEAD_S
    if controller == "feedforward":
        from echoguide.robot.feedforward import FEEDFORWARD_LEAD_S, FeedForwardController

        ctl, default_lead = FeedForwardController(), FEEDFORWARD_LEAD_S
    return UltrasoundServo(kinematics, tip_offset_us_mm=tip_offset_us_mm, predictor=_predictor(predictor),
                           lead_s=default_lead if lead_s is None else lead_s, registration=registration,
                           controller=ctl)


def _predictor(name: str):
    if name == "none":
        return None
    from echoguide.robot.predict import make_predictor

    return make_predictor(name)


def run_servo_case(bpm: float, *, predictor: str = "none", seed: int = 0, duration_s: float = 15.0,
                   stroke_mm: float = THESIS_CAM_STROKE_MM, variability: float = 0.0,
                   premature_beat_rate: float = 0.0, probe_drift_mm_s: float = 0.0, lead_s: float | None = None,
                   registration: str = "trajectory", scene: str = "tank", controller: str = "pd",
                   robot=None, rr_ms=None, systole_law=None, progress: bool = False) -> tuple[ServoCase, object]:
    """Run one closed-loop case; returns the case and the full :class:`~echoguide.pipeline.ServoRun`.

    ``lead_s``: how far past "now" a predictor is asked; default :data:`PREDICTOR_LEAD_S`.
    ``registration``: one of :data:`REGISTRATIONS` (see the module docstring).
    ``scene``: one of :data:`SCENES` ("tank": the thesis' cam; "heart": the simulated beating heart,
    :func:`echoguide.sim.rigs.servo_heart_rig`, whose annulus moves the full human PC1; ``stroke_mm``
    and ``probe_drift_mm_s`` apply to the tank only).
    ``controller``: one of :data:`CONTROLLERS` (see :func:`make_servo`).
    ``robot``: the simulated plant (default the Phantom-like :class:`~echoguide.sim.robot.SimulatedPhantom`
    at the rig's resting wrist); a callable ``wrist0_mm -> plant`` builds it for the rig.
    ``rr_ms``: the heart's rhythm from a recorded RR series (ms; :mod:`echoguide.experiments.rr_series`)
    instead of the simulator's; ``bpm`` should be its mean rate over the run.
    ``systole_law``: ``(T60_s, exponent)``, a systole law other than the simulator's default
    (heart only; :class:`~echoguide.sim.cardiac.CardiacRhythm`), the predictor not told.
    """
    from echoguide.pipeline import servo_heart_rig, servo_metrics, servo_tank_rig, simulate_servo
    from echoguide.sim.cardiac import CardiacRhythm
    from echoguide.track import InstrumentModel, InstrumentTracker
    from echoguide.track.target import TargetTracker

    if not (math.isfinite(duration_s) and duration_s > SETTLE_S + 1.0):
        raise ValueError(f"duration_s must exceed {SETTLE_S + 1.0} s, got {duration_s}")
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose from {SCENES}")
    irregular = variability > 0 or premature_beat_rate > 0 or rr_ms is not None
    if (rr_ms is not None or systole_law is not None) and scene != "heart":
        raise ValueError("rr_ms and systole_law apply to the heart scene only")
    if scene == "heart":
        if probe_drift_mm_s:
            raise ValueError("probe_drift_mm_s applies to the tank scene only")
        given = None
        if rr_ms is not None:
            from echoguide.experiments.rr_series import rhythm_from_rr

            given = rhythm_from_rr(rr_ms, duration_s + 2.0, systole_law)
        rig = servo_heart_rig(bpm=bpm, variability=variability, premature_beat_rate=premature_beat_rate,
                              seed=seed, duration_s=duration_s + 2.0, rhythm=given, systole_law=systole_law)
        rhythm = rig.scene.rhythm if irregular else None
    else:
        rhythm = None
        if irregular:
            rhythm = CardiacRhythm.generate(duration_s + 2.0, bpm=bpm, variability=variability,
                                            premature_beat_rate=premature_beat_rate, seed=seed)
        rig = servo_tank_rig(bpm=bpm, rhythm=rhythm, seed=seed, cam_stroke_mm=stroke_mm,
                             tip_offset_us_mm=TIP_OFFSET_US_MM, probe_drift_mm_s=probe_drift_mm_s)
    servo = make_servo(rig.kinematics, rig.tip_offset_us_mm, predictor=predictor, controller=controller,
                       lead_s=lead_s, registration=make_registration(registration, drifting=bool(probe_drift_mm_s)))
    plant = robot(rig.wrist0_mm) if callable(robot) else robot
    run = simulate_servo(rig, duration_s, servo=servo, robot=plant,
                         instrument_tracker=InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)),
                         target_tracker=TargetTracker(), progress=progress)
    metrics = servo_metrics(run, start_s=SETTLE_S, max_lag_s=min(0.5, 0.45 * 60.0 / bpm)).as_dict()
    metrics["tracking_compute_ms"] = run.tracking_compute_ms
    if rhythm is not None:
        from echoguide.experiments.rhythm import recovery_summary

        metrics["rhythm"] = recovery_summary(run, rhythm.r_peaks_s, rhythm.premature, start_s=SETTLE_S)
    law = getattr(servo.predictor, "systole_law", None)
    if law is not None:  # the EKG-aided predictor's systole law, learned from the motion (its start: 0.35 s, 1/2)
        metrics["learned_systole_law"] = {"T60_s": round(float(law[0]), 4), "exponent": round(float(law[1]), 3),
                                          "changes": int(servo.predictor.n_law_changes)}
    ctl = servo.controller
    if getattr(ctl, "model", None) is not None:
        m = ctl.model
        metrics["identified_model"] = {"mass_kg": [round(float(x), 4) for x in m.mass_kg],
                                       "damping_N_per_mm_s": [round(float(x), 6) for x in m.damping_N_per_mm_s],
                                       "valid": [bool(x) for x in m.valid]}
    axis_r = run.motion_axis_robot
    axis_us = rig.motion_axis_us
    sl = slice(None, None, 5)
    tgt = run.desired_tip_mm @ axis_r
    mean = float(np.mean(tgt[run.t_s >= SETTLE_S]))
    err = np.linalg.norm(run.tip_mm - run.desired_tip_mm, axis=1)
    case = ServoCase(predictor, float(bpm), metrics, run.t_s[sl], tgt[sl] - mean, (run.tip_mm @ axis_r)[sl] - mean,
                     run.volume_t_s, run.target_us_mm @ axis_us, run.target_true_us_mm @ axis_us, err[sl])
    return case, run


def run_servo_experiment(out_dir, *, bpms: Sequence[float] = (20.0, 40.0, 60.0),
                         predictors: Sequence[str] = ("none",), seed: int = 0, quick: bool = False,
                         stroke_mm: float = THESIS_CAM_STROKE_MM, variability: float = 0.0,
                         premature_beat_rate: float = 0.0, probe_drift_mm_s: float = 0.0,
                         duration_s: float | None = None, registration: str = "trajectory",
                         scene: str = "tank", controller: str | None = None, plant: dict | None = None,
                         rr_ms=None, systole_law=None, progress: bool = True) -> ServoExperimentResult:
    """Run every predictor at every rate (same seed, same scene), write JSON, plots and a table.

    Parameters
    ----------
    out_dir : str or os.PathLike
    bpms : rates (cycles per minute), each in [20, 200].
    predictors : names from :data:`echoguide.robot.predict.PREDICTORS`, or "none" (the thesis).
    seed : scene, speckle and rhythm seed.
    quick : shorter runs (settling plus 4 s).
    stroke_mm : cam travel peak to peak (default :data:`THESIS_CAM_STROKE_MM`).
    variability, premature_beat_rate : beat-to-beat RR variability and premature-beat fraction
        (0: the thesis' constant-speed motor).
    probe_drift_mm_s : speed of a probe drifting relative to the robot (0: clamped, as in the thesis).
    duration_s : run length; default settling plus max(10 s, 4 cycles).
    registration : one of :data:`REGISTRATIONS` (see the module docstring).
    scene : one of :data:`SCENES`; "heart" writes ``heart_servo.png`` (tip against target and the
        error over time, one panel per rate).
    controller : one of :data:`CONTROLLERS`; default "pd" on the tank (the thesis), "feedforward"
        on the heart. The "none" predictor has no trajectory to feed forward: it is the thesis' PD
        on the newest target either way (the baseline).
    plant : the simulated robot's deviation from the nominal Phantom-like plant, for robustness:
        ``mass_scale`` (x 0.228 kg), ``coulomb_N``, ``command_delay_s``; the controller is not told.
    rr_ms : (n,) a recorded RR series (ms) as the heart's rhythm (heart only); ``bpms`` is then
        replaced by the series' own mean rate over the run (default duration: settling + 60 s).
    systole_law : (T60_s, exponent), the heart's systole ``T60_s * (RR / 1 s) ** exponent`` instead of
        the simulator's ``0.35 s * sqrt(RR)`` (heart only); the predictors' settings unchanged.
    """
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; choose from {SCENES}")
    if scene == "heart" and probe_drift_mm_s:
        raise ValueError("probe_drift_mm_s applies to the tank scene only")
    controller = controller or ("feedforward" if scene == "heart" else "pd")
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose from {CONTROLLERS}")
    plant = dict(plant or {})
    unknown = set(plant) - {"mass_scale", "coulomb_N", "command_delay_s"}
    if unknown:
        raise ValueError(f"unknown plant options {sorted(unknown)}")
    robot = None
    if plant:
        from echoguide.sim.robot import SimulatedPhantom

        kw = {"mass_kg": 0.228 * float(plant.get("mass_scale", 1.0)), "coulomb_N": float(plant.get("coulomb_N", 0.0)),
              "command_delay_s": float(plant.get("command_delay_s", 0.0))}
        robot = lambda wrist0_mm: SimulatedPhantom(wrist_mm=wrist0_mm, **kw)  # noqa: E731
    if rr_ms is not None:
        from echoguide.experiments.rr_series import mean_bpm, rhythm_from_rr

        if scene != "heart":
            raise ValueError("rr_ms applies to the heart scene only")
        if duration_s is None:
            duration_s = SETTLE_S + 60.0
        rhythm = rhythm_from_rr(rr_ms, duration_s + 2.0)  # fails here if the series is too short
        bpms = [round(mean_bpm(rhythm, 0.0, duration_s), 1)]
    out = prepare_out_dir(out_dir)
    bpms = [float(b) for b in bpms]
    if not bpms or any(not (20.0 <= b <= 200.0) for b in bpms):
        raise ValueError(f"bpms must be rates in [20, 200], got {bpms}")
    if not predictors:
        raise ValueError("predictors must not be empty")
    make_registration(registration)  # fail before the first run
    if not (math.isfinite(stroke_mm) and stroke_mm > 0):
        raise ValueError(f"stroke_mm must be positive, got {stroke_mm}")
    figures: dict = {}
    cases = []
    settings = {"seed": int(seed), "quick": bool(quick), "stroke_mm": float(stroke_mm), "bpms": bpms,
                "predictors": list(predictors), "variability": float(variability),
                "premature_beat_rate": float(premature_beat_rate), "probe_drift_mm_s": float(probe_drift_mm_s),
                "registration": registration, "scene": scene, "controller": controller, "plant": plant,
                "systole_law": None if systole_law is None else [float(v) for v in systole_law],
                "rr_series": None if rr_ms is None else {"beats": int(np.asarray(rr_ms).size),
                                                         "mean_ms": round(float(np.mean(rr_ms)), 1),
                                                         "sd_ms": round(float(np.std(rr_ms)), 1)},
                "duration_s": (float(duration_s) if duration_s is not None else
                               f"{SETTLE_S:g} + {'4' if quick else 'max(10, 4 cycles)'}"),
                "tip_offset_us_mm": list(TIP_OFFSET_US_MM) if scene == "tank" else None, "settle_s": SETTLE_S,
                "timing": {"rate_hz": 25.0, "imaging_delay_s": 0.03, "tracking_s": 0.03, "control_hz": 1000.0},
                "gains": {"kp_N_per_mm": 0.22, "kd_N_per_mm_s": 0.005}}
    from echoguide._progress import Progress

    with Progress("servo", total=len(bpms) * len(predictors), unit="run", enabled=progress) as bar:
        for pred in predictors:
            figures[pred] = {}
            for bpm in bpms:
                dur = duration_s if duration_s is not None else SETTLE_S + (4.0 if quick else max(10.0, 4 * 60.0 / bpm))
                bar.stage(f"{scene}: predictor {pred}, {bpm:g} bpm, {dur:g} s simulated")
                case, _ = run_servo_case(bpm, predictor=pred, seed=seed, duration_s=dur, stroke_mm=stroke_mm,
                                         variability=variability, premature_beat_rate=premature_beat_rate,
                                         probe_drift_mm_s=probe_drift_mm_s, registration=registration,
                                         scene=scene, controller=controller, robot=robot, rr_ms=rr_ms,
                                         systole_law=systole_law)
                case.metrics["duration_s"] = float(dur)
                figures[pred][_bpm_key(bpm)] = case.metrics
                cases.append(case)
                bar.update(1)
    thesis = thesis_figures("robot_servo")
    thesis_target = thesis_figures("target_tracking")
    paths = {"json": out / "servo.json", "markdown": out / "servo.md", "fig4_6": out / "fig4_6_target.png",
             "fig4_7": out / "fig4_7_servo.png"}
    if len(predictors) > 1:
        paths["prediction"] = out / "prediction.png"
    if scene == "heart":
        paths["heart"] = out / "heart_servo.png"
        write_bytes_atomic(paths["heart"], _plot_tracking(cases, predictors))
    if any("rhythm" in c.metrics for c in cases):
        paths["beats"] = out / "beats.png"
        write_bytes_atomic(paths["beats"], _plot_beats(cases, predictors))
    write_bytes_atomic(paths["fig4_6"], _plot_target(cases))
    write_bytes_atomic(paths["fig4_7"], _plot_servo(cases, predictors[0]))
    if "prediction" in paths:
        write_bytes_atomic(paths["prediction"], _plot_prediction(cases, predictors))
    write_bytes_atomic(paths["markdown"], _markdown(figures, settings, thesis, thesis_target).encode("utf-8"))
    write_json_atomic(paths["json"], {"experiment": "servo", "settings": settings, "predictors": figures,
                                      "thesis": {"robot_servo": thesis, "target_tracking": thesis_target}})
    return ServoExperimentResult(figures, settings, {k: str(v) for k, v in paths.items()}, tuple(cases))


def _bpm_key(bpm: float) -> str:
    return f"{bpm:g}"


def _fmt(v, nd=2):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def _markdown(figures: dict, settings: dict, thesis: dict, thesis_target: dict) -> str:
    if settings.get("scene") == "heart":
        where = (f"Simulated beating heart (X fiducial on the mitral annulus, the human PC1, 14.4 mm peak to peak), "
                 f"seed {settings['seed']}")
    else:
        where = f"Simulated tank, cam stroke {settings['stroke_mm']:g} mm peak to peak, seed {settings['seed']}"
    ctl = settings.get("controller", "pd")
    ctl_text = ("PD with velocity feed-forward" if ctl == "pd" else
                "PD plus inverse-dynamics feed-forward of the predicted trajectory through the online-identified "
                "model (echoguide.robot.feedforward); 'none' is the thesis' PD")
    lines = ["# Servo experiment (thesis section 4.2, Figs. 4.6-4.7)", "",
             f"{where}; 25 volumes/s, 30 ms imaging + 30 ms tracking, 1 kHz PD (kp 0.22 N/mm, kd 0.005 N/(mm/s)); "
             f"controller: {ctl_text}. Runs of {settings.get('duration_s', '—')} s; figures over the steady state "
             f"after {settings['settle_s']:g} s.", ""]
    if settings.get("plant"):
        lines.append(f"Plant deviating from the nominal: {settings['plant']} (the controller is not told).")
    if settings["variability"] or settings["premature_beat_rate"]:
        lines.append(f"Rhythm: RR variability {settings['variability']:g}, premature beats "
                     f"{settings['premature_beat_rate']:g} of beats.")
    if settings["probe_drift_mm_s"]:
        lines.append(f"Probe drifting {settings['probe_drift_mm_s']:g} mm/s relative to the robot.")
    lines.append(f"Registration: {settings['registration']} (see echoguide.experiments.servo).")
    lines += ["", "| predictor | bpm | tip RMS (mm) | thesis | tip max (mm) | thesis | lag (ms) | thesis "
              "| target RMS (mm) | target max (mm) | registration error: workspace (mm) | rotation (deg) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by_t = thesis["by_bpm"]
    for pred, by in figures.items():
        for bpm, m in by.items():
            t = by_t.get(bpm, {})
            lines.append(f"| {pred} | {bpm} | {_fmt(m['rms_mm'])} | {_fmt(t.get('rms_mm'), 1)} | {_fmt(m['max_mm'])} | "
                         f"{_fmt(t.get('max_mm'), 1)} | {_fmt(m['lag_ms'], 0)} | {_fmt(t.get('lag_ms'), 0)} | "
                         f"{_fmt(m['target_rms_mm'])} | {_fmt(m['target_max_mm'])} | "
                         f"{_fmt(m['registration_workspace_error_mm'])} | {_fmt(m['registration_error_deg'], 1)} |")
    rows = [(pred, bpm, m["rhythm"]) for pred, by in figures.items() for bpm, m in by.items() if "rhythm" in m]
    if rows:
        lines += ["", "Per beat (R-peak to R-peak) and after premature beats: recovery = beats from the premature "
                  "contraction until the per-beat max error is back within the envelope (P95 of the regular "
                  "beats' max; see echoguide.experiments.rhythm).", "",
                  "| predictor | bpm | beats | premature beats | worst beat max (mm) | envelope (mm) | recovery (beats) "
                  "| recovery (s) | per premature beat: t (s), coupling / premature / next beats' max (mm) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for pred, bpm, r in rows:
            ev = "; ".join(f"{e['r_peak_s']:.2f} s: {_fmt(e['coupling_max_mm'])} / "
                           + " / ".join(_fmt(x) for x in e["beat_max_mm"]) + f" -> {e['recovery_beats']}"
                           for e in r["events"]) or "—"
            rec = r["recovery_beats_max"]
            worst = max(r["per_beat"]["max_mm"]) if r["per_beat"]["max_mm"] else None
            rec_s = r.get("recovery_s_max")
            lines.append(f"| {pred} | {bpm} | {r['beats']} | {r['premature_beats']} | {_fmt(worst)} | "
                         f"{_fmt(r['envelope_mm'])} | {'—' if rec is None else rec} | {_fmt(rec_s)} | {ev} |")
    lines += ["", f"Thesis target tracking (Fig. 4.6, 60 bpm): RMS {thesis_target['rms_mm']} mm, max "
              f"{thesis_target['max_mm']} mm, {thesis_target['imaging_transfer_ms']} + "
              f"{thesis_target['compute_ms']} ms delay.", ""]
    return "\n".join(lines)


def _plot_target(cases) -> bytes:
    """Fig. 4.6: tracked vs actual target along the cam axis at the highest rate (first predictor)."""
    c = max((c for c in cases if c.predictor == cases[0].predictor), key=lambda c: c.bpm)
    fig = new_figure(7.0, 3.0)
    ax = fig.add_subplot(1, 1, 1)
    span = (c.volume_t_s >= SETTLE_S) & (c.volume_t_s <= SETTLE_S + 3 * 60.0 / c.bpm)
    t = c.volume_t_s[span]
    mean = np.nanmean(c.true_mm[span])
    ax.plot(t, c.true_mm[span] - mean, "--", color="0.3", label="actual target")
    ax.plot(t, c.tracked_mm[span] - mean, "-", color="C3", label="tracked target")
    m = c.metrics
    ax.set_title(f"Target tracking at {c.bpm:g} bpm (RMS {m['target_rms_mm']:.2f} mm, max {m['target_max_mm']:.2f} mm)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position along cam axis (mm)")
    ax.legend(loc="upper right", fontsize=8)
    return png_bytes(fig)


def _plot_servo(cases, predictor: str) -> bytes:
    """Fig. 4.7: target and tip along the cam axis, one panel per rate."""
    mine = [c for c in cases if c.predictor == predictor]
    fig = new_figure(7.0, 2.3 * len(mine))
    for i, c in enumerate(mine):
        ax = fig.add_subplot(len(mine), 1, i + 1)
        span = (c.t_s >= SETTLE_S) & (c.t_s <= SETTLE_S + min(3 * 60.0 / c.bpm, c.t_s[-1] - SETTLE_S))
        ax.plot(c.t_s[span], c.target_mm[span], "--", color="0.3", label="target (+ offset)")
        ax.plot(c.t_s[span], c.tip_mm[span], "-", color="C0", label="robot tip")
        m = c.metrics
        ax.set_title(f"{c.bpm:g} bpm ({predictor}): max {m['max_mm']:.1f} mm, RMS {m['rms_mm']:.1f} mm, "
                     f"lag {m['lag_ms']:.0f} ms", fontsize=9)
        ax.set_ylabel("mm")
        if i == 0:
            ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("time (s)")
    return png_bytes(fig)


def _plot_tracking(cases, predictors) -> bytes:
    """Per rate: target and tip along the motion axis (every predictor), and the 3-D tip error over time."""
    bpms = sorted({c.bpm for c in cases})
    fig = new_figure(8.0, 3.6 * len(bpms))
    for i, bpm in enumerate(bpms):
        ax = fig.add_subplot(2 * len(bpms), 1, 2 * i + 1)
        ax2 = fig.add_subplot(2 * len(bpms), 1, 2 * i + 2, sharex=ax)
        first = True
        for j, pred in enumerate(predictors):
            c = next((c for c in cases if c.predictor == pred and c.bpm == bpm), None)
            if c is None:
                continue
            span = (c.t_s >= SETTLE_S) & (c.t_s <= SETTLE_S + min(4 * 60.0 / c.bpm, c.t_s[-1] - SETTLE_S))
            if first:
                ax.plot(c.t_s[span], c.target_mm[span], "--", color="0.2", lw=1.5, label="target (+ offset)")
                first = False
            m = c.metrics
            ax.plot(c.t_s[span], c.tip_mm[span], "-", color=f"C{j}", lw=1.0, label=f"tip, {pred}")
            if c.error_mm is not None:
                ax2.plot(c.t_s[span], c.error_mm[span], "-", color=f"C{j}", lw=1.0,
                         label=f"{pred}: RMS {m['rms_mm']:.2f}, max {m['max_mm']:.2f} mm")
        ax.set_title(f"{bpm:g} bpm: tip against target along the motion axis", fontsize=9)
        ax.set_ylabel("mm")
        ax.legend(loc="upper right", fontsize=7)
        ax2.set_ylabel("tip error (mm)")
        ax2.legend(loc="upper right", fontsize=7)
    ax2.set_xlabel("time (s)")
    return png_bytes(fig)


def _plot_beats(cases, predictors) -> bytes:
    """Per-beat maximum tip error against beat start, one panel per rate, premature beats marked."""
    bpms = sorted({c.bpm for c in cases if "rhythm" in c.metrics})
    fig = new_figure(7.5, 2.4 * len(bpms))
    for i, bpm in enumerate(bpms):
        ax = fig.add_subplot(len(bpms), 1, i + 1)
        for j, pred in enumerate(predictors):
            c = next((c for c in cases if c.predictor == pred and c.bpm == bpm and "rhythm" in c.metrics), None)
            if c is None:
                continue
            r = c.metrics["rhythm"]
            pb = r["per_beat"]
            ax.plot(pb["r_peak_s"], pb["max_mm"], "o-", ms=3, lw=1.0, color=f"C{j}",
                    label=f"{pred} (max {r['max_mm']:.2f} mm, recovery {r['recovery_beats_max']})")
        for e in r["events"]:
            ax.axvline(e["r_peak_s"], color="0.5", ls=":", lw=1.0)
        ax.axhline(3.0, color="C3", ls="--", lw=0.8)
        ax.set_title(f"{bpm:g} bpm: per-beat max tip error (dotted: premature R-peaks; dashed: 3 mm)", fontsize=9)
        ax.set_ylabel("mm")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_xlabel("beat start (s)")
    return png_bytes(fig)


def _plot_prediction(cases, predictors) -> bytes:
    """Target, tip without prediction and tip with each predictor over a few beats, at the highest rate."""
    top = max(c.bpm for c in cases)
    fig = new_figure(7.5, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    first = True
    for j, pred in enumerate(predictors):
        c = next(c for c in cases if c.predictor == pred and c.bpm == top)
        span = (c.t_s >= SETTLE_S) & (c.t_s <= SETTLE_S + 3 * 60.0 / c.bpm)
        if first:
            ax.plot(c.t_s[span], c.target_mm[span], "--", color="0.2", lw=1.5, label="target (+ offset)")
            first = False
        ax.plot(c.t_s[span], c.tip_mm[span], "-", color=f"C{j}", lw=1.0,
                label=f"tip, {pred} (RMS {c.metrics['rms_mm']:.2f} mm, lag {c.metrics['lag_ms']:.0f} ms)")
    ax.set_title(f"Robot tip with and without motion prediction, {top:g} bpm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position along cam axis (mm)")
    ax.legend(loc="upper right", fontsize=7)
    return png_bytes(fig)
