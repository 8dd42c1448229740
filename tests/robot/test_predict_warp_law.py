"""EKGAidedFourier learns the heart's systole law (issue 18, item 3) instead of assuming the simulator's.

Same protocol as test_predict.py (predict_support.simulate), on an irregular rhythm (10 % RR
variability, 5 % premature beats) whose systole follows a law other than the predictor's start
(0.35 s * sqrt(RR)): only a rhythm whose RR varies tells the law apart (at a steady rate only the
product T60 * RR ** b shows, and the law rightly stays).
"""

from __future__ import annotations

import numpy as np
import pytest

from echoguide.robot.predict import EKGAidedFourier
from predict_support import simulate


def _rms(learn, law, seed=2):
    err, _, settled, _, p = simulate("ekg-fourier", bpm=75, variability=0.1, premature=0.05, seed=seed,
                                     duration_s=30.0, systole_law=law, learn_warp=learn)
    return float(np.sqrt(np.mean(err[settled] ** 2))), p


@pytest.mark.parametrize("law", [(0.25, 0.0), (0.45, 1.0)], ids=["fixed-systole", "proportional-systole"])
def test_a_heart_with_another_systole_law_is_learned_and_predicted_better(law):
    rms_fixed, p_fixed = _rms(False, law)
    rms_learned, p = _rms(True, law)
    print(law, "start law:", round(rms_fixed, 3), "mm; learned", p.systole_law, round(rms_learned, 3), "mm")
    assert p_fixed.systole_law == (0.35, 0.5) and p_fixed.n_law_changes == 0
    t60, b = p.systole_law
    assert t60 == pytest.approx(law[0], rel=0.10)  # the learned systole after a 1 s interval, within 10 %
    assert abs(b - law[1]) <= 0.25  # the exponent within one search step
    assert rms_learned < 0.8 * rms_fixed  # at least 20 % lower error than with the textbook start


def test_the_start_law_stays_where_the_motion_cannot_tell_it_apart():
    p = simulate("ekg-fourier", bpm=60, seed=2, duration_s=20.0, systole_law=(0.25, 0.0))[4]
    assert p.systole_law == (0.35, 0.5) and p.n_law_changes == 0  # a steady rate: not identifiable


def test_learning_can_be_turned_off_and_bad_settings_are_refused():
    assert EKGAidedFourier(learn_warp=False).learn_warp is False
    with pytest.raises(ValueError, match="systole_exponent"):
        EKGAidedFourier(systole_exponent=1.5)
    with pytest.raises(TypeError, match="learn_warp"):
        EKGAidedFourier(learn_warp="yes")
    with pytest.raises(ValueError, match="relearn_s"):
        EKGAidedFourier(relearn_s=0.0)
