"""Instrument and target tracking in 3D ultrasound (thesis chapters 3 and 4).

``InstrumentTracker`` finds a straight instrument with a generalized Radon
transform over line segments, an NCC gate on its cross-section and passive
markers for tip and roll.
"""

from echoguide.track.instrument import InstrumentModel, InstrumentPose, InstrumentTracker
from echoguide.track.radon import RadonSampler, line_integral

__all__ = ["InstrumentModel", "InstrumentPose", "InstrumentTracker", "RadonSampler", "line_integral"]
