"""Real-time 3D ultrasound simulator: probe geometry, image formation, scenes, motion, and the devices it simulates.

It implements each device interface of :mod:`echoguide.devices`: a volume
source (:class:`SimulatedSource`), a robot (:class:`SimulatedPhantom`, paced
on the host clock by :class:`PacedRobot`) and an EKG (:class:`SimulatedEkg`);
the servo rigs (:mod:`echoguide.sim.rigs`) put the robot-held instrument
into a scene. It imports no tracker, robot controller, renderer, stream or
runtime module.

Quick start::

    from echoguide.sim import BeatingHeartScene, SimulatedSource
    for frame in SimulatedSource(BeatingHeartScene(seed=1), n_frames=25):
        frame.volume, frame.truth
"""

from echoguide.sim.acoustics import Acoustics
from echoguide.sim.cardiac import CardiacRhythm, contraction, leaflet_opening
from echoguide.sim.motion import CamProfile, MitralMotion
from echoguide.sim.objects import MATERIALS, Instrument, InstrumentPlacement, MarkerLayout, Material, XTarget
from echoguide.sim.probe import MODERN_PROBE, THESIS_PROBE, ProbeGeometry, probe_preset
from echoguide.sim.scenes import (SCENES, BeatingHeartScene, FrameTruth, Scene, ServoTankScene, SimulatedVolume,
                                  TankScene, TankTrial, make_scene, tank_protocol)
from echoguide.sim.simulator import SceneFrame, Simulator, TissuePrimitive
from echoguide.sim.ekg import SimulatedEkg
from echoguide.sim.rigs import ServoRig, servo_heart_rig, servo_tank_rig
from echoguide.sim.robot import PacedRobot, SimulatedPhantom
from echoguide.sim.source import SimulatedSource

__all__ = [
    "Acoustics", "CardiacRhythm", "contraction", "leaflet_opening", "CamProfile", "MitralMotion",
    "MATERIALS", "Instrument", "InstrumentPlacement", "MarkerLayout", "Material", "XTarget",
    "MODERN_PROBE", "THESIS_PROBE", "ProbeGeometry", "probe_preset",
    "SCENES", "BeatingHeartScene", "FrameTruth", "Scene", "ServoTankScene", "SimulatedVolume", "TankScene",
    "TankTrial", "make_scene", "tank_protocol", "SceneFrame", "Simulator", "TissuePrimitive",
    "SimulatedSource", "SimulatedEkg", "ServoRig", "servo_heart_rig", "servo_tank_rig", "PacedRobot",
    "SimulatedPhantom",
]
