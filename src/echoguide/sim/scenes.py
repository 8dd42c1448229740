"""Simulated scenes: the thesis' water tank, a beating heart, and the chapter 4 servo tank.

A scene knows what is in the field at any time (:meth:`Scene.frame_at`) and
the ground truth that goes with it (:meth:`Scene.truth_at`);
:meth:`Scene.simulate` renders both into a :class:`SimulatedVolume`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from echoguide import geometry
from echoguide.sim.acoustics import Acoustics
from echoguide.sim.cardiac import CardiacRhythm, contraction, leaflet_opening
from echoguide.sim.motion import CamProfile, MitralMotion
from echoguide.sim.objects import Instrument, InstrumentPlacement, XTarget
from echoguide.sim.probe import THESIS_PROBE, ProbeGeometry
from echoguide.sim.simulator import SceneFrame, Simulator, TissuePrimitive
from echoguide.volume import Volume

__all__ = ["FrameTruth", "SimulatedVolume", "Scene", "TankScene", "BeatingHeartScene", "ServoTankScene",
           "TankTrial", "tank_protocol", "SCENES", "make_scene"]

PoseSpec = InstrumentPlacement | Callable[[float], InstrumentPlacement] | None


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one simulated volume (us frame, mm, rad)."""

    t_s: float
    frame_index: int
    scene: str
    cardiac_phase: float | None = None
    instrument_tip_mm: np.ndarray | None = None
    instrument_direction: np.ndarray | None = None
    instrument_roll_rad: float | None = None
    instrument_markers_mm: np.ndarray | None = None
    """(3, 3): ring 1, ring 2 and the visible helix point, on the shaft axis; None without markers."""
    us_from_instr: np.ndarray | None = None
    target_position_mm: np.ndarray | None = None
    target_direction1: np.ndarray | None = None
    target_direction2: np.ndarray | None = None
    target_normal: np.ndarray | None = None
    us_from_target: np.ndarray | None = None

    def to_dict(self) -> dict:
        """JSON-able dict (arrays as nested lists, None kept)."""
        out = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            out[name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


@dataclass(frozen=True)
class SimulatedVolume:
    """A rendered volume with its ground truth."""

    volume: Volume
    truth: FrameTruth


def _instrument_truth(instrument: Instrument | None, pose: InstrumentPlacement | None) -> dict:
    if instrument is None or pose is None:
        return {}
    markers = None
    if instrument.markers is not None:
        offs = instrument.markers.marker_offsets_mm(pose.roll_rad)
        markers = pose.tip_mm[None, :] + offs[:, None] * pose.direction[None, :]
    return dict(instrument_tip_mm=pose.tip_mm.copy(), instrument_direction=pose.direction.copy(),
                instrument_roll_rad=pose.roll_rad, instrument_markers_mm=markers,
                us_from_instr=pose.us_from_instr)


def _target_truth(target: XTarget | None) -> dict:
    if target is None:
        return {}
    return dict(target_position_mm=target.center_mm.copy(), target_direction1=target.direction1.copy(),
                target_direction2=target.direction2.copy(), target_normal=target.normal,
                us_from_target=target.us_from_target)


class Scene(ABC):
    """Base class: a simulator, the static tissue echo, and a time-dependent scene."""

    name = "scene"

    def __init__(self, *, probe: ProbeGeometry = THESIS_PROBE, acoustics: Acoustics | None = None,
                 seed: int = 0, backend: str = "numba") -> None:
        self.seed = int(seed)
        self.simulator = Simulator(probe, acoustics if acoustics is not None else self.default_acoustics(),
                                   seed=self.seed, backend=backend)
        static = self.static_tissue()
        self._static_echo = None
        if static:
            self._static_echo = self.simulator.empty_echo()
            self.simulator.add_tissue(self._static_echo, static)

    @property
    def probe(self) -> ProbeGeometry:
        return self.simulator.probe

    @classmethod
    def default_acoustics(cls) -> Acoustics:
        return Acoustics()

    def static_tissue(self) -> tuple[TissuePrimitive, ...]:
        """Tissue that never moves (rendered once at construction)."""
        return ()

    @abstractmethod
    def frame_at(self, t_s: float) -> SceneFrame:
        """What is in the field at ``t_s`` (moving parts only; static tissue is added by render)."""

    @abstractmethod
    def truth_at(self, t_s: float, frame_index: int, frame: SceneFrame) -> FrameTruth:
        """Ground truth for ``frame``."""

    def simulate(self, t_s: float, frame_index: int = 0, *, return_envelope: bool = False):
        """Render the scene at ``t_s``.

        Returns a :class:`SimulatedVolume` (and the float32 envelope before log
        compression if ``return_envelope``).
        """
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s}")
        if int(frame_index) < 0:
            raise ValueError(f"frame_index must be >= 0, got {frame_index}")
        frame = self.frame_at(float(t_s))
        res = self.simulator.render(frame, t_s=t_s, frame_index=frame_index, static_echo=self._static_echo,
                                    return_envelope=return_envelope)
        vol, env = res if return_envelope else (res, None)
        out = SimulatedVolume(vol, self.truth_at(float(t_s), int(frame_index), frame))
        return (out, env) if return_envelope else out


def _resolve_pose(spec: PoseSpec, t_s: float) -> InstrumentPlacement | None:
    if spec is None or isinstance(spec, InstrumentPlacement):
        return spec
    pose = spec(t_s)
    if pose is not None and not isinstance(pose, InstrumentPlacement):
        raise TypeError(f"instrument pose callback must return InstrumentPlacement or None, got {type(pose).__name__}")
    return pose


class _WaterTank(Scene):
    """Water (anechoic) over an absorptive rubber mat at the bottom of the field."""

    def __init__(self, *, mat_depth_mm: float | None = None, **kw) -> None:
        probe = kw.get("probe", THESIS_PROBE)
        self.mat_depth_mm = float(mat_depth_mm if mat_depth_mm is not None else 0.9 * probe.extent_mm[2])
        super().__init__(**kw)

    @classmethod
    def default_acoustics(cls) -> Acoustics:
        # Water barely attenuates (0.0022 dB/cm/MHz); the TGC of a tank set-up is flat, and
        # the gain is up, so the electronic noise floor shows (about -50 dB).
        return Acoustics(attenuation_db_cm_mhz=0.0022, tgc_compensation=1.0, noise_level=0.003)

    def static_tissue(self) -> tuple[TissuePrimitive, ...]:
        z = self.mat_depth_mm
        return (
            TissuePrimitive("halfspace", np.array([0.0, 0.0, z]), (0, 0, 0), echogenicity=0.02, edge_mm=1.0),
            TissuePrimitive("box", np.array([0.0, 0.0, z]), (1e3, 1e3, 0.4), echogenicity=0.06, edge_mm=0.8,
                            field_offset=(40.0, 0.0, 0.0)),
        )


class TankScene(_WaterTank):
    """Thesis chapter 3 tank: an instrument on a positioning stage in water (Fig. 3.5).

    Parameters
    ----------
    instrument : Instrument
    pose : InstrumentPlacement or callable t_s -> InstrumentPlacement or None
    probe, acoustics, seed, backend : see :class:`Scene`.
    mat_depth_mm : depth of the absorptive mat's surface (default 90 % of the depth).
    """

    name = "tank"

    def __init__(self, instrument: Instrument | None = None, pose: PoseSpec = None, **kw) -> None:
        self.instrument = instrument if instrument is not None else Instrument()
        if pose is None:
            pose = tank_protocol(phis_deg=(20.0,), n_positions=1, probe=kw.get("probe", THESIS_PROBE))[0].pose
        self.pose = pose
        super().__init__(**kw)

    @classmethod
    def protocol_sweep(cls, instrument: Instrument | None = None, **kw) -> "TankScene":
        """A tank whose stage steps through :func:`tank_protocol` (7 angles x 5 positions), one trial per volume."""
        probe = kw.get("probe", THESIS_PROBE)
        trials = tank_protocol(probe=probe)
        rate = probe.rate_hz

        def pose_at(t_s: float) -> InstrumentPlacement:
            return trials[int(math.floor(t_s * rate + 1e-6)) % len(trials)].pose

        scene = cls(instrument, pose_at, **kw)
        scene.trials = trials
        return scene

    def frame_at(self, t_s: float) -> SceneFrame:
        pose = _resolve_pose(self.pose, t_s)
        return SceneFrame(instrument=self.instrument if pose is not None else None, instrument_pose=pose)

    def truth_at(self, t_s, frame_index, frame) -> FrameTruth:
        return FrameTruth(t_s, frame_index, self.name, **_instrument_truth(frame.instrument, frame.instrument_pose))


@dataclass(frozen=True)
class TankTrial:
    """One stage position of the tank protocol."""

    phi_deg: float
    position_index: int
    pose: InstrumentPlacement


def tank_protocol(*, phis_deg=(0, 10, 20, 30, 40, 50, 60), n_positions: int = 5, step_mm: float = 10.0,
                  probe: ProbeGeometry = THESIS_PROBE, roll_step_deg: float = 72.0) -> list[TankTrial]:
    """The Fig. 3.5 protocol: tilt phi about the probe's y axis, five positions 1 cm apart.

    Position 0 puts the tip at the centre of the field; positions 1-4 move it
    ``step_mm`` laterally (-x, +x) and axially (-z, +z). The shaft rises from
    the tip toward the probe side: direction (-cos phi, 0, -sin phi). Each
    position also turns the roll by ``roll_step_deg`` (for the marker driver).
    """
    if not 1 <= n_positions <= 5:
        raise ValueError(f"n_positions must be in 1..5, got {n_positions}")
    center = np.array([0.0, 0.0, probe.extent_mm[2] / 2])
    offsets = [(0, 0, 0), (-step_mm, 0, 0), (step_mm, 0, 0), (0, 0, -step_mm), (0, 0, step_mm)]
    trials = []
    for phi in phis_deg:
        p = math.radians(float(phi))
        d = np.array([-math.cos(p), 0.0, -math.sin(p)])
        for n in range(n_positions):
            pose = InstrumentPlacement(center + np.asarray(offsets[n], dtype=float), d,
                                  math.radians(roll_step_deg * n + 10.0))
            trials.append(TankTrial(float(phi), n, pose))
    return trials


class ServoTankScene(_WaterTank):
    """Thesis chapter 4 tank: the X target on a cam moving in 1-D, the instrument held by a robot.

    Parameters
    ----------
    instrument_pose : InstrumentPlacement, callable t_s -> InstrumentPlacement, or None
        The pose the (simulated) robot holds at acquisition time. Default: a
        fixed pose with the tip 6 mm above the target's mean position.
    bpm : float
        Cam rate (constant-rate motor, as in the thesis' tank).
    rhythm : CardiacRhythm, optional
        Drive the cam from this rhythm instead (beat-to-beat variability,
        premature beats); ``bpm`` is then ignored.
    cam_stroke_mm : float, optional
        Peak-to-peak travel of the follower (mm). Default: the full PC1 of
        the human mitral motion (14.4 mm, variance 21.75 mm^2).
    cam_axis : (3,) direction of the cam's travel in the us frame (default +x,
        "left to right" as in Fig. 4.5).
    target_center_mm : (3,) mean target position.
    """

    name = "servo-tank"

    def __init__(self, instrument_pose: PoseSpec = None, *, instrument: Instrument | None = None,
                 bpm: float = 60.0, rhythm: CardiacRhythm | None = None, cam_stroke_mm: float | None = None,
                 cam_axis=(1.0, 0.0, 0.0), target_center_mm=None, **kw) -> None:
        probe = kw.get("probe", THESIS_PROBE)
        scale = 1.0
        if cam_stroke_mm is not None:
            if not (math.isfinite(cam_stroke_mm) and cam_stroke_mm > 0):
                raise ValueError(f"cam_stroke_mm must be positive, got {cam_stroke_mm}")
            scale = float(cam_stroke_mm) / CamProfile(60.0).stroke_mm
        self.cam = CamProfile(bpm, scale=scale) if rhythm is None else CamProfile(rhythm=rhythm, scale=scale)
        axis = np.asarray(cam_axis, dtype=float)
        if axis.shape != (3,) or np.linalg.norm(axis) == 0:
            raise ValueError("cam_axis must be a non-zero 3-vector")
        self.cam_axis = axis / np.linalg.norm(axis)
        c = np.array([0.0, 0.0, 0.6 * probe.extent_mm[2]]) if target_center_mm is None else \
            np.asarray(target_center_mm, dtype=float)
        s = 1 / math.sqrt(2)
        self.target_rest = XTarget(c, np.array([s, s, 0.0]), np.array([s, -s, 0.0]))
        self.instrument = instrument if instrument is not None else Instrument.servo_anchor_driver()
        if instrument_pose is None:
            d = np.array([-0.5, 0.0, -0.866])
            instrument_pose = InstrumentPlacement(c + np.array([0.0, 0.0, -6.0]), d, 0.3)
        self.instrument_pose = instrument_pose
        super().__init__(**kw)

    def target_at(self, t_s: float) -> XTarget:
        return self.target_rest.moved(float(self.cam.position_mm(t_s)) * self.cam_axis)

    def frame_at(self, t_s: float) -> SceneFrame:
        pose = _resolve_pose(self.instrument_pose, t_s)
        return SceneFrame(instrument=self.instrument if pose is not None else None, instrument_pose=pose,
                          target=self.target_at(t_s))

    def truth_at(self, t_s, frame_index, frame) -> FrameTruth:
        return FrameTruth(t_s, frame_index, self.name, cardiac_phase=float(self.cam.phase(t_s)),
                          **_instrument_truth(frame.instrument, frame.instrument_pose),
                          **_target_truth(frame.target))


class BeatingHeartScene(Scene):
    """A beating left heart seen from the apex: walls, blood, mitral annulus and leaflets.

    The probe sits on the apex (top of the field). The left-ventricular wall
    is an ellipsoidal shell open at its base, which contracts with the
    cardiac cycle; the mitral annulus (a torus) sits at the base and follows
    the annulus centroid trajectory of :class:`~echoguide.sim.motion.MitralMotion`
    (PC1 along the beam, toward the apex in systole); two leaflets hinge on it
    and open in early diastole and at the atrial kick; papillary muscles
    rise from the wall; the left atrium lies beyond. The X target rides on the
    annulus; the instrument enters through the atrium toward it.

    The X fiducial (thesis 4.1.2: "two crossed strings that is easily added to
    an annuloplasty ring") is carried by the ring, which sits on the atrial
    side of the annulus: the crossing is held ``target_atrial_mm`` (6 mm) on
    the atrial side (+z, away from the probe) of the annulus' centre line and
    ``target_radial_mm`` (11 mm) from the annulus centre toward -x, i.e. at the
    inner edge of the fibrous ring (radius 13 mm, tube radius 2.5 mm): the X
    straddles the ring, its inner half over the edge of the orifice. Its
    plane is the annulus plane (normal along the beam) and its strings run 45
    degrees either side of the radial direction, so neither lies along the
    ring's bright torus. 6 mm off the ring's centre line the strings clear
    the torus and the closed leaflets (which bulge ~2-3 mm toward the atrium)
    by more than the axial resolution plus the tracker's side lines; at 4 mm
    the tissue 2 mm from a string outshone it in a quarter of the cardiac
    phases. The open leaflets swing toward the apex, away from it. The
    strings are as echogenic as the servo tank's (0.25), 12 mm long, 0.6 mm
    thick, and the X moves rigidly with :meth:`annulus_center_at`. (The
    crossing lies 57-71 mm deep over a beat, so an instrument tip held 5 mm
    beyond it on the atrial side is near the far end of the 80 mm field, and
    little of a shaft leaving it away from the probe is in view.)

    Parameters
    ----------
    bpm, variability, premature_beat_rate : passed to
        :meth:`~echoguide.sim.cardiac.CardiacRhythm.generate`.
    duration_s : length of the generated rhythm (times outside raise).
    instrument, instrument_pose : as for :class:`TankScene`; default an anchor
        driver whose tip drifts slowly (a surgeon's hand) near the target.
    with_target : put the X target on the annulus.
    rhythm : a given :class:`~echoguide.sim.cardiac.CardiacRhythm` (e.g. a recorded RR series) instead
        of the generated one (``bpm`` and the rest then only describe it).
    systole_law : (T60_s, exponent) for the generated rhythm (see
        :class:`~echoguide.sim.cardiac.CardiacRhythm`); default the simulator's.
    """

    name = "beating-heart"

    def __init__(self, *, bpm: float = 60.0, variability: float = 0.0, premature_beat_rate: float = 0.0,
                 duration_s: float = 120.0, instrument: Instrument | None = None, instrument_pose: PoseSpec = None,
                 with_target: bool = True, rhythm: CardiacRhythm | None = None, systole_law=None, **kw) -> None:
        probe = kw.get("probe", THESIS_PROBE)
        seed = int(kw.get("seed", 0))
        self.rhythm = rhythm if rhythm is not None else CardiacRhythm.generate(
            duration_s, bpm=bpm, variability=variability, premature_beat_rate=premature_beat_rate, seed=seed,
            systole_law=systole_law)
        # PC1 toward the apex = toward the probe (-z); PC2 lateral (+x); PC3 completes a rotation.
        self.scene_from_pc = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
        self.motion = MitralMotion(self.rhythm, scene_from_pc=self.scene_from_pc)
        depth = probe.extent_mm[2]
        self.depth_scale = depth / 80.0
        self.annulus_rest = np.array([0.0, 0.0, 0.74 * depth])
        self.annulus_radius_mm = 13.0
        self.instrument = instrument if instrument is not None else Instrument.anchor_driver()
        self.instrument_pose = instrument_pose if instrument_pose is not None else self._default_pose
        self.with_target = bool(with_target)
        super().__init__(**kw)

    def _default_pose(self, t_s: float) -> InstrumentPlacement:
        """Tip drifting slowly (+-3 mm, 0.1-0.2 Hz) near the target, shaft out through the atrium."""
        base = self.annulus_rest + np.array([-4.0, 0.0, -10.0])
        wob = np.array([3.0 * math.sin(2 * math.pi * 0.13 * t_s), 2.0 * math.sin(2 * math.pi * 0.07 * t_s + 1.0),
                        3.0 * math.sin(2 * math.pi * 0.11 * t_s + 2.0)])
        ang = math.radians(45.0 + 6.0 * math.sin(2 * math.pi * 0.05 * t_s))
        d = np.array([math.sin(ang), 0.15 * math.sin(2 * math.pi * 0.04 * t_s), math.cos(ang)])
        return InstrumentPlacement(base + wob, d, 0.5 + 0.3 * math.sin(2 * math.pi * 0.03 * t_s))

    def static_tissue(self) -> tuple[TissuePrimitive, ...]:
        # Chest wall / pericardium just under the probe.
        return (TissuePrimitive("box", np.array([0.0, 0.0, 1.5]), (1e3, 1e3, 1.5), echogenicity=0.25, edge_mm=1.0,
                                field_offset=(0.0, 20.0, 0.0)),)

    def annulus_center_at(self, t_s: float) -> np.ndarray:
        return self.annulus_rest + self.motion.displacement_mm(t_s, frame="scene")

    # X fiducial on the annuloplasty ring (see the class docstring): centre this far from the annulus
    # centre toward -x (inside the ring's 13 mm radius), this far on the atrial side (+z) of the ring's
    # centre line, strings this many degrees either side of the radial direction, in the annulus plane.
    target_radial_mm = 11.0
    target_atrial_mm = 6.0
    target_string_angle_deg = 45.0
    target_string_length_mm = 12.0
    target_echogenicity = 0.25  # as the servo tank's X (XTarget's default)

    def target_at(self, t_s: float) -> XTarget | None:
        """The X fiducial at ``t_s`` (None without target); it moves rigidly with :meth:`annulus_center_at`."""
        if not self.with_target:
            return None
        c = self.annulus_center_at(t_s) + np.array([-self.target_radial_mm, 0.0, self.target_atrial_mm])
        a = math.radians(self.target_string_angle_deg)
        radial = np.array([-1.0, 0.0, 0.0])  # from the annulus centre toward the X's side of the ring
        across = np.array([0.0, 1.0, 0.0])
        d1 = math.cos(a) * radial + math.sin(a) * across
        d2 = -math.sin(a) * radial + math.cos(a) * across
        return XTarget(c, d1, d2, string_length_mm=self.target_string_length_mm,
                       echogenicity=self.target_echogenicity)

    def frame_at(self, t_s: float) -> SceneFrame:
        phase = float(self.rhythm.phase(t_s))
        squeeze = float(contraction(phase))
        opening = float(leaflet_opening(phase))
        ann = self.annulus_center_at(t_s)
        ds = self.depth_scale
        tissue = []
        # Left ventricle: shell from the apex (near the probe) to the annulus, open at the base.
        lv_rest = np.array([26.0, 24.0, 0.5 * self.annulus_rest[2] + 3.0 * ds])
        lv_c = np.array([0.0, 0.0, 0.5 * (self.annulus_rest[2] + 4.0 * ds)])
        base_shift = ann[2] - self.annulus_rest[2]
        semi = lv_rest * np.array([1 - 0.12 * squeeze, 1 - 0.12 * squeeze, 1.0])
        semi[2] = lv_rest[2] + 0.5 * base_shift
        center = lv_c + np.array([0.0, 0.0, 0.5 * base_shift])
        thick = 9.0 + 3.0 * squeeze
        tissue.append(TissuePrimitive("shell", center, tuple(semi), echogenicity=0.085, thickness_mm=thick,
                                      edge_mm=1.5, material_scale=tuple(lv_rest / semi), anchor_mm=lv_c,
                                      clip_z_mm=ann[2] - center[2] - 1.0))
        # Papillary muscles: solid ellipsoids rising from the lateral walls toward the leaflets.
        for side, off in ((-1.0, 23.0), (1.0, 57.0)):
            pc = np.array([side * 0.62 * semi[0], 0.0, center[2] + 0.25 * semi[2]])
            rot = geometry.axis_angle_to_rotation(np.array([0.0, 1.0, 0.0]), side * math.radians(20.0))
            tissue.append(TissuePrimitive("ellipsoid", pc, (4.0, 4.0, 9.0 - 2.0 * squeeze), echogenicity=0.09,
                                          rotation=rot, edge_mm=1.5, field_offset=(off, 0.0, 0.0)))
        # Left atrium beyond the valve: thin shell, only its far half.
        la_c = ann + np.array([0.0, 0.0, 14.0 * ds])
        flip = np.diag([1.0, -1.0, -1.0])  # local z toward the probe
        tissue.append(TissuePrimitive("shell", la_c, (21.0, 19.0, 15.0 * ds), echogenicity=0.07, thickness_mm=3.0,
                                      rotation=flip, edge_mm=1.2, clip_z_mm=-2.0, anchor_mm=self.annulus_rest
                                      + np.array([0.0, 0.0, 14.0 * ds]), field_offset=(0.0, 31.0, 0.0)))
        # Mitral annulus: a fibrous ring.
        tissue.append(TissuePrimitive("torus", ann, (self.annulus_radius_mm, 2.5, 0.0), echogenicity=0.16,
                                      edge_mm=1.0, anchor_mm=self.annulus_rest, field_offset=(11.0, 7.0, 0.0)))
        # Leaflets: plates hinged at the annulus, closed (nearly flat, slightly toward the atrium)
        # in systole and swinging toward the apex (-z) when open.
        for sign, length, off in ((1.0, 14.0, 71.0), (-1.0, 9.0, 97.0)):
            beta = math.radians(-12.0 + 82.0 * opening)
            u = np.array([-sign * math.cos(beta), 0.0, -math.sin(beta)])  # from the hinge inward
            hinge = ann + np.array([sign * (self.annulus_radius_mm - 1.0), 0.0, 0.0])
            n = np.cross(u, np.array([0.0, 1.0, 0.0]))
            rot = np.column_stack([u, np.array([0.0, 1.0, 0.0]), n])
            tissue.append(TissuePrimitive("box", hinge + 0.5 * length * u, (0.5 * length, 10.0, 0.7),
                                          echogenicity=0.12, rotation=rot, edge_mm=0.8,
                                          field_offset=(off, 13.0, 0.0)))
        pose = _resolve_pose(self.instrument_pose, t_s)
        return SceneFrame(tissue=tuple(tissue), blood_echogenicity=0.003,
                          instrument=self.instrument if pose is not None else None, instrument_pose=pose,
                          target=self.target_at(t_s))

    def truth_at(self, t_s, frame_index, frame) -> FrameTruth:
        return FrameTruth(t_s, frame_index, self.name, cardiac_phase=float(self.rhythm.phase(t_s)),
                          **_instrument_truth(frame.instrument, frame.instrument_pose),
                          **_target_truth(frame.target))


SCENES: dict[str, type[Scene]] = {"tank": TankScene, "beating-heart": BeatingHeartScene,
                                   "servo-tank": ServoTankScene}


SCENE_ALIASES = {"heart": "beating-heart"}
"""Older spellings :func:`make_scene` accepts."""


def make_scene(name: str, **kw) -> Scene:
    """Construct a scene by name (``tank``, ``beating-heart``, ``servo-tank``; ``heart``: ``beating-heart``)."""
    try:
        cls = SCENES[SCENE_ALIASES.get(name, name)]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; choose from {sorted(SCENES)}") from None
    return cls(**kw)
