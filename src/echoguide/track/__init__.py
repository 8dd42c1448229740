"""Instrument and target tracking in 3D ultrasound (thesis chapters 3 and 4).

``InstrumentTracker`` finds a straight instrument with a generalized Radon
transform over line segments, an NCC gate on its cross-section and passive
markers for tip and roll. ``TargetTracker`` finds the X fiducial of chapter 4
(two crossed strings) with the same machinery, never taking the instrument's
shaft for a string.
"""

from echoguide.track.instrument import InstrumentModel, InstrumentPose, InstrumentTracker
from echoguide.track.radon import RadonSampler, line_integral, tracking_problem
from echoguide.track.target import TargetModel, TargetPose, TargetTracker

__all__ = ["InstrumentModel", "InstrumentPose", "InstrumentTracker", "RadonSampler", "line_integral",
           "TargetModel", "TargetPose", "TargetTracker", "tracking_problem"]
