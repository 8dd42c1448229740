"""Instrument tracking inside the closed-loop heart servo (the live demo's scene), replayed in simulated time.

The robot holds the anchor driver's tip 5 mm from the X on the beating mitral annulus
(:func:`echoguide.sim.rigs.servo_heart_rig`, EKG-aided predictor as in ``echoguide demo``): the
shaft pivots about its port in the atrial wall, moves up to ~5 mm and ~10 degrees between volumes
at 25 Hz (twice that when the tracker sees only every second volume, as the real-time demo does
when it falls behind), slides up to ~6 mm along itself, leaves the field's far edge at the deep
phase of the beat (only 17-20 mm of it in view) and runs beside the annulus and leaflets.
:func:`echoguide.pipeline.simulate_servo` runs the loop in simulated time with modelled tracking
durations, so the run is the same on every machine; ground truth from the simulator.

Tolerances (the demo's needs: every local-tracking failure costs a whole-volume search of
80-240 ms, every wrong pose corrupts the registration): no local-tracking failure after the first
acquisition; every tip within 2 mm of the truth (median <= 0.5 mm); the axis never reversed,
within 3 degrees in >= 97 % of the volumes and never beyond 4 degrees (in the longer replays a
few of the hardest volumes, when only every second one is tracked, come out at 3-5 degrees).
Measured when written: 0 failures, tip error median 0.25 / 0.28 mm, max 1.3 / 0.6 mm, axis error
max 2.4 / 2.0 degrees (90 bpm, every volume / 60 bpm, every second volume). The tracker before
this test: 8 / 11 failures, tips up to 10 mm off, an axis 55 degrees off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import geometry
from echoguide.experiments.servo import PREDICTOR_LEAD_S
from echoguide.pipeline import PipelineTiming, servo_heart_rig, simulate_servo
from echoguide.robot.predict import make_predictor
from echoguide.robot.servo import UltrasoundServo
from echoguide.track import InstrumentModel, InstrumentTracker
from echoguide.track.target import TargetTracker


class _Recorder:
    """Forwards ``update`` to the tracker and keeps (pose, truth) for every tracked volume."""

    def __init__(self, tracker: InstrumentTracker, truths: dict) -> None:
        self.tracker = tracker
        self.truths = truths
        self.log: list = []

    def update(self, volume):
        had_line = self.tracker._line is not None  # a local-tracking step, not a first detection
        pose = self.tracker.update(volume)
        self.log.append((had_line, pose, self.truths[round(float(volume.timestamp_s), 6)]))
        return pose


def _replay(bpm: float, seed: int, duration_s: float, tracking_s: float) -> list:
    rig = servo_heart_rig(bpm=bpm, seed=seed)
    truths: dict = {}
    render = rig.scene.simulate

    def simulate(t_s, index=None):
        out = render(t_s, index)
        truths[round(float(out.volume.timestamp_s), 6)] = out.truth
        return out

    rig.scene.simulate = simulate
    servo = UltrasoundServo(rig.kinematics, tip_offset_us_mm=rig.tip_offset_us_mm,
                            predictor=make_predictor("ekg-fourier"), lead_s=PREDICTOR_LEAD_S)
    recorder = _Recorder(InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)), truths)
    simulate_servo(rig, duration_s, servo=servo, instrument_tracker=recorder, target_tracker=TargetTracker(),
                   timing=PipelineTiming(instrument_tracking_s=tracking_s))
    return recorder.log


@pytest.mark.parametrize("bpm, seed, tracking_s", [(90.0, 0, 0.030), (60.0, 1, 0.070)],
                         ids=["90bpm-every-volume", "60bpm-every-second-volume"])
@pytest.mark.slow
def test_local_tracking_holds_the_instrument_in_the_closed_loop_heart(bpm, seed, tracking_s):
    log = _replay(bpm, seed, 6.0, tracking_s)
    local = [(pose, truth) for had_line, pose, truth in log if had_line]
    assert len(local) >= (100 if tracking_s < 0.04 else 60)
    failures = [truth.t_s for pose, truth in local if pose.status != "tracking"]
    assert not failures, failures
    tips, angs = [], []
    for _, pose, truth in log:
        assert pose.found
        assert np.dot(pose.direction, truth.instrument_direction) > 0  # tip -> handle, not reversed
        tips.append(float(np.linalg.norm(pose.tip_mm - truth.instrument_tip_mm)))
        angs.append(math.degrees(geometry.line_angle_rad(pose.direction, truth.instrument_direction)))
    assert max(tips) <= 2.0, (max(tips), log[int(np.argmax(tips))][2].t_s)
    assert np.median(tips) <= 0.5
    assert np.mean(np.array(angs) <= 3.0) >= 0.97, sorted(angs)[-5:]
    assert max(angs) <= 4.0, (max(angs), log[int(np.argmax(angs))][2].t_s)


def test_first_detection_takes_the_candidate_whose_markers_are_identified():
    """At the first volume of the heart servo with seed 3 two candidates on the same shaft pass the gates,
    one with its markers identified and one without (the visible tip there ends 5 mm short of the true one:
    tissue touches it), scoring 76.8 and 76.9. Until 2026-12-25 the higher score won and the tip came out
    5.0 mm off (5.9 mm at the next volume, both trackers of the replays above with seed 3); the markers,
    the instrument's own signature, now decide on the same line: tip within 1 mm (measured 0.22 mm)."""
    rig = servo_heart_rig(bpm=60.0, seed=3)
    out = rig.scene.simulate(0.0, 0)
    pose = InstrumentTracker(InstrumentModel.from_instrument(rig.scene.instrument)).detect(out.volume)
    assert pose.found and pose.tip_source == "markers"
    assert float(np.linalg.norm(pose.tip_mm - out.truth.instrument_tip_mm)) <= 1.0
