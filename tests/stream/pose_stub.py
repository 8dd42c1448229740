"""The pose a stand-in tracker returns to the stream servers' tests (what ``TrackingServer`` reads of a pose)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class StubPose:
    found: bool
    status: str
    us_from_instr: np.ndarray | None = None
    us_from_target: np.ndarray | None = None
