"""Simulated servo rigs: a scene, a robot-held instrument through a port, and the true registration.

A :class:`ServoRig` is the simulator's whole set-up for the closed loop: the
scene (whose instrument is posed by the rig), the true ``robot_from_us``
(fixed, or a callable for a drifting probe), the port kinematics, the
resting wrist and the desired tip offset, the target's true path and the
EKG's R-peaks. The loop never reads it: the simulated devices built from it
(:mod:`echoguide.runtime.simulated`) and the metrics do.
:func:`servo_tank_rig` is the thesis' chapter 4 tank, :func:`servo_heart_rig`
the beating heart of the demo.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from echoguide import geometry
from echoguide.devices.port_kinematics import PortKinematics
from echoguide.sim.objects import InstrumentPlacement
from echoguide.sim.probe import THESIS_PROBE
from echoguide.sim.scenes import BeatingHeartScene, ServoTankScene

__all__ = ["ServoRig", "servo_tank_rig", "servo_heart_rig"]


@dataclass
class ServoRig:
    """A simulated servo set-up: the scene, the true registration, the robot's kinematics.

    Parameters
    ----------
    scene : Scene
        Its instrument pose must be ``rig.instrument_placement`` (a callable
        reading the pose the rig was last told, see :meth:`hold`).
    robot_from_us : (4, 4) array or callable t_s -> (4, 4)
        The true registration (a callable for a moving probe).
    kinematics : PortKinematics
    tip_offset_us_mm : (3,) desired tip position relative to the target, us frame.
    wrist0_mm : (3,) initial wrist position (robot frame).
    target_center_us : callable t_s -> (3,) true target position in the us frame.
    motion_axis_us : (3,) the target's direction of travel (us frame), for the 1-D plots and the lag.
    r_peaks_s : (n,) times of the EKG R-peaks (for predictors that use them), or None.
    """

    scene: object
    robot_from_us: np.ndarray | Callable
    kinematics: PortKinematics
    tip_offset_us_mm: np.ndarray
    wrist0_mm: np.ndarray
    target_center_us: Callable
    motion_axis_us: np.ndarray
    r_peaks_s: np.ndarray | None = None
    _placement: object = field(default=None, repr=False)

    def robot_from_us_at(self, t_s: float) -> np.ndarray:
        T = self.robot_from_us
        return T(t_s) if callable(T) else T

    def placement_for_wrist(self, wrist_mm, t_s: float):
        """The instrument's true pose in the us frame for a true wrist position at ``t_s``."""
        us_from_instr = geometry.invert_transform(self.robot_from_us_at(t_s)) @ self.kinematics.robot_from_instr(wrist_mm)
        return InstrumentPlacement(us_from_instr[:3, 3], us_from_instr[:3, 2], float(geometry.roll_from_frame(us_from_instr)))

    def hold(self, placement) -> None:
        """Set the pose that :meth:`instrument_placement` returns (the next render uses it)."""
        self._placement = placement

    def instrument_placement(self, t_s: float):
        return self._placement

    def desired_tip_robot(self, t_s: float) -> np.ndarray:
        """True desired tip (robot frame): the true target plus the offset, through the true registration."""
        p_us = np.asarray(self.target_center_us(t_s), dtype=float) + self.tip_offset_us_mm
        return geometry.apply_transform(self.robot_from_us_at(t_s), p_us)


def servo_tank_rig(*, bpm: float = 60.0, rhythm=None, seed: int = 0, cam_stroke_mm: float | None = None,
                   shaft_length_mm: float = 150.0,
                   port_distance_mm: float = 75.0, tip_offset_us_mm=(0.0, 0.0, -6.0),
                   shaft_elevation_deg: float = 25.0, roll_rad: float = math.pi,
                   robot_from_us: np.ndarray | Callable | None = None, probe_drift_mm_s: float = 0.0,
                   probe=None) -> ServoRig:
    """The thesis' chapter 4 tank (Fig. 4.5): X target on a cam, robot-held anchor driver through a port.

    The target moves along the probe's x axis ("left to right") following PC1
    of the mitral motion (:class:`~echoguide.sim.CamProfile`). The tip rests
    ``tip_offset_us_mm`` from the target's mean position; the shaft leaves
    toward -x, ``shaft_elevation_deg`` above the plane of the transducer face
    (the thesis' phi of Fig. 3.5), with the helical marker's mid-turn facing
    the probe (``roll_rad`` = pi: near roll 0 the helix's two ends both face
    it and the roll read-out is ambiguous), and the port is
    ``port_distance_mm`` up the shaft from the resting tip, the wrist
    ``shaft_length_mm`` up. The robot base frame is rotated 30 degrees from
    the us frame about (1, 1, 0) and offset, so that registration errors in
    rotation matter, with its origin near the resting wrist. ``cam_stroke_mm``:
    the follower's peak-to-peak travel (default the full human PC1, 14.4 mm).
    ``probe_drift_mm_s``: the probe, and the scene it images, slide relative
    to the robot at this speed along us (0.6, 0, 0.8) (with the default
    registration only; 0: clamped, as in the thesis).
    """
    probe = THESIS_PROBE if probe is None else probe
    centre = np.array([0.0, 0.0, 0.6 * probe.extent_mm[2]])
    el = math.radians(shaft_elevation_deg)
    d_us = np.array([-math.cos(el), 0.0, -math.sin(el)])  # tip -> handle, toward -x and the probe
    rig = _port_rig(centre, tip_offset_us_mm, d_us, roll_rad=roll_rad, shaft_length_mm=shaft_length_mm,
                    port_distance_mm=port_distance_mm, robot_from_us=robot_from_us, probe_drift_mm_s=probe_drift_mm_s)
    scene = ServoTankScene(rig.instrument_placement, bpm=bpm, rhythm=rhythm, cam_stroke_mm=cam_stroke_mm,
                           target_center_mm=centre, seed=seed, probe=probe)
    rig.scene = scene
    rig.target_center_us = lambda t: scene.target_at(t).center_mm
    rig.motion_axis_us = scene.cam_axis.copy()
    if rhythm is not None:
        rig.r_peaks_s = np.asarray(rhythm.r_peaks_s, dtype=float)
    else:
        period = 60.0 / float(bpm)
        rig.r_peaks_s = np.arange(0.0, 3600.0, period)  # cam phase 0 at t = 0
    rig.hold(rig.placement_for_wrist(rig.wrist0_mm, 0.0))
    return rig


def servo_heart_rig(*, bpm: float = 60.0, variability: float = 0.0, premature_beat_rate: float = 0.0,
                    seed: int = 0, duration_s: float = 3600.0, tip_offset_us_mm=(0.0, 0.0, 5.0),
                    approach_deg: float = 70.0, roll_rad: float = math.pi, shaft_length_mm: float = 150.0,
                    port_distance_mm: float = 40.0, probe=None, rhythm=None, systole_law=None) -> ServoRig:
    """The servo inside the simulated beating heart (:class:`~echoguide.sim.BeatingHeartScene`).

    The probe is on the apex; the X fiducial rides on the annuloplasty ring
    at the mitral annulus, which moves with the human mitral motion (PC1
    along the beam, 14.4 mm peak to peak) at the rhythm's rate. The anchor
    driver enters through a port in the left-atrial wall (thesis section
    3.3.3): the shaft leaves the tip toward +x and away from the probe,
    ``approach_deg`` from the beam axis, so its acoustic shadow falls
    beyond the valve, not on the fiducial. The tip is held
    ``tip_offset_us_mm`` from the target (default 5 mm on its atrial side).
    The rhythm (``bpm``, ``variability``, ``premature_beat_rate``, ``seed``)
    drives both the valve and the simulated EKG's R-peaks; it is generated
    for ``duration_s``; ``rhythm``: a given :class:`~echoguide.sim.cardiac.CardiacRhythm` instead
    (``bpm`` should then be its mean rate: the tip's rest point is the target's mean over one beat of it);
    ``systole_law``: ``(T60_s, exponent)``, another systole law for the generated rhythm.
    """
    probe = THESIS_PROBE if probe is None else probe
    holder: dict = {}
    scene = BeatingHeartScene(bpm=bpm, variability=variability, premature_beat_rate=premature_beat_rate,
                              duration_s=duration_s, instrument_pose=lambda t: holder["rig"].instrument_placement(t),
                              seed=seed, probe=probe, rhythm=rhythm, systole_law=systole_law)
    beat = np.linspace(0.0, 60.0 / bpm, 50, endpoint=False) + float(scene.rhythm.r_peaks_s[0])
    centre = np.mean([scene.target_at(float(t)).center_mm for t in beat], axis=0)
    a = math.radians(approach_deg)
    d_us = np.array([math.sin(a), 0.0, math.cos(a)])  # tip -> handle: through the atrium
    rig = _port_rig(centre, tip_offset_us_mm, d_us, roll_rad=roll_rad, shaft_length_mm=shaft_length_mm,
                    port_distance_mm=port_distance_mm)
    holder["rig"] = rig
    rig.scene = scene
    rig.target_center_us = lambda t: scene.target_at(t).center_mm
    rig.motion_axis_us = np.asarray(scene.scene_from_pc[:, 0], dtype=float).copy()
    rig.r_peaks_s = np.asarray(scene.rhythm.r_peaks_s, dtype=float)
    rig.hold(rig.placement_for_wrist(rig.wrist0_mm, 0.0))
    return rig


def _port_rig(centre_us, tip_offset_us_mm, d_us, *, roll_rad: float, shaft_length_mm: float,
              port_distance_mm: float, robot_from_us=None, probe_drift_mm_s: float = 0.0) -> ServoRig:
    """The robot side of a rig: port, wrist and registration for a tip resting at ``centre + offset``.

    ``d_us``: unit shaft direction from the tip toward the handle (us frame).
    The default robot base frame is rotated 30 degrees from the us frame
    about (1, 1, 0) and offset, so that registration errors in rotation
    matter, with its origin near the resting wrist.
    """
    offset = np.asarray(tip_offset_us_mm, dtype=float)
    tip0_us = np.asarray(centre_us, dtype=float) + offset
    port_us = tip0_us + port_distance_mm * d_us
    wrist_us = tip0_us + shaft_length_mm * d_us
    if robot_from_us is None:
        R = geometry.axis_angle_to_rotation(np.array([1.0, 1.0, 0.0]) / math.sqrt(2), math.radians(30.0))
        robot_from_us = geometry.make_transform(R, -R @ wrist_us + np.array([10.0, -5.0, 20.0]))
        if probe_drift_mm_s:
            base, v = robot_from_us, float(probe_drift_mm_s) * np.array([0.6, 0.0, 0.8])
            robot_from_us = lambda t_s: base @ geometry.make_transform(None, v * t_s)  # noqa: E731
    elif probe_drift_mm_s:
        raise ValueError("probe_drift_mm_s applies to the default registration; pass a callable robot_from_us instead")
    T0 = robot_from_us(0.0) if callable(robot_from_us) else robot_from_us
    port_robot = geometry.apply_transform(T0, port_us)
    # gimbal roll in the robot frame that gives the instrument a roll of roll_rad in the us frame at rest
    us_instr = geometry.frame_from_axis(tip0_us, d_us, roll_rad)
    roll_robot = float(geometry.roll_from_frame(T0 @ us_instr))
    kin = PortKinematics(port_robot, shaft_length_mm, roll_robot)
    return ServoRig(scene=None, robot_from_us=robot_from_us, kinematics=kin, tip_offset_us_mm=offset,
                    wrist0_mm=geometry.apply_transform(T0, wrist_us), target_center_us=lambda t: None,
                    motion_axis_us=np.zeros(3))
