"""Registration filter: Eq. 4.2 samples, clustering rejects outliers, quaternion mean, forgetting window."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echoguide import geometry
from echoguide.robot import RegistrationFilter, registration_sample

TRUE = geometry.make_transform(geometry.axis_angle_to_rotation(np.array([0.3, -1.0, 0.5]), 0.8),
                               np.array([120.0, -40.0, 75.0]))  # robot_from_us


def _noisy(rng, T, sigma_t=0.6, sigma_deg=0.4):
    R = geometry.axis_angle_to_rotation(rng.normal(size=3), math.radians(sigma_deg) * abs(rng.normal()))
    return geometry.make_transform(R @ T[:3, :3], T[:3, 3] + rng.normal(scale=sigma_t, size=3))


def test_sample_from_eq_4_2_recovers_the_registration():
    rng = np.random.default_rng(0)
    wrist_from_robot = geometry.make_transform(geometry.axis_angle_to_rotation(rng.normal(size=3), 0.4),
                                               rng.normal(size=3) * 30)
    instr_from_wrist = geometry.make_transform(translation_mm=np.array([0.0, 0.0, -150.0]))
    # choose us_from_instr consistent with TRUE: robot_from_us = inv(us_from_instr @ instr_from_wrist @ wrist_from_robot)
    us_from_instr = geometry.compose(geometry.invert_transform(TRUE), geometry.invert_transform(wrist_from_robot),
                                     geometry.invert_transform(instr_from_wrist))
    np.testing.assert_allclose(registration_sample(us_from_instr, instr_from_wrist, wrist_from_robot), TRUE,
                               atol=1e-9)


def test_largest_cluster_wins_and_outliers_are_outvoted():
    rng = np.random.default_rng(1)
    f = RegistrationFilter()
    for n in range(60):
        if n % 6 == 5:  # a misidentified marker: the tip is 8 mm off along the shaft, roll 40 degrees off
            wrong = geometry.make_transform(geometry.axis_angle_to_rotation(np.array([0, 0, 1.0]), 0.7) @ TRUE[:3, :3],
                                            TRUE[:3, 3] + np.array([8.0, 0.0, 0.0]))
            est = f.add(_noisy(rng, wrong))
        else:
            est = f.add(_noisy(rng, TRUE))
    assert len(est.cluster_sizes) >= 2 and est.cluster_size == 50
    assert np.linalg.norm(est.translation_mm - TRUE[:3, 3]) < 0.3  # mean of 50 samples of 0.6 mm noise
    assert math.degrees(geometry.rotation_angle_rad(est.robot_from_us[:3, :3], TRUE[:3, :3])) < 0.3
    assert 0.6 < est.spread_mm < 1.4  # sqrt(3) * 0.6 mm expected
    assert geometry.is_rigid(est.robot_from_us)


def test_quaternion_signs_are_aligned_before_averaging():
    f = RegistrationFilter()
    q = geometry.rotation_to_quaternion(TRUE[:3, :3])
    for k in range(10):
        # the same rotation handed in as q and -q: both must land in one cluster with the right mean
        R = geometry.quaternion_to_rotation(q if k % 2 else -q)
        est = f.add(geometry.make_transform(R, TRUE[:3, 3]))
    assert est.cluster_sizes == (10,)
    assert geometry.quaternion_angle_rad(est.quaternion, q) < 1e-9


def test_window_follows_a_drifting_probe():
    """Probe drifting 1 mm/s sampled at 25 Hz: a 25-sample window stays within 1 mm of the truth."""
    rng = np.random.default_rng(2)
    still, sliding = RegistrationFilter(), RegistrationFilter(window=25)
    worst_sliding, final_still = 0.0, None
    for n in range(500):  # 20 s
        T = TRUE.copy()
        T[:3, 3] += np.array([1.0, 0.0, 0.0]) * (n / 25.0)
        sample = _noisy(rng, T)
        es = sliding.add(sample)
        final_still = still.add(sample)
        if n > 25:
            worst_sliding = max(worst_sliding, float(np.linalg.norm(es.translation_mm - T[:3, 3])))
    assert worst_sliding < 1.0
    assert np.linalg.norm(final_still.translation_mm - T[:3, 3]) > 3.0  # the thesis' static model lags


def test_bad_inputs():
    with pytest.raises(ValueError, match="sigma_t_mm"):
        RegistrationFilter(sigma_t_mm=0)
    with pytest.raises(ValueError, match="window"):
        RegistrationFilter(window=0)
    f = RegistrationFilter()
    with pytest.raises(ValueError, match="no registration samples"):
        f.estimate()
    with pytest.raises(ValueError, match="rigid"):
        f.add(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="robot_from_us"):
        f.add(np.eye(3))


def test_thirty_percent_misidentified_markers_are_rejected():
    """Issue 5 must-show: 30 % gross outliers (tip shifted 5-15 mm along the shaft by a misread marker)."""
    rng = np.random.default_rng(7)
    instr_from_wrist = geometry.make_transform(translation_mm=np.array([0.0, 0.0, 150.0]))
    f = RegistrationFilter()
    n, outliers, inside_gate = 200, 0, 0
    for k in range(n):
        # the robot moves about; the instrument pose follows from the true registration
        wrist_from_robot = geometry.make_transform(geometry.axis_angle_to_rotation(rng.normal(size=3), 0.3),
                                                   rng.normal(size=3) * 20.0)
        us_from_instr = geometry.compose(geometry.invert_transform(TRUE), geometry.invert_transform(wrist_from_robot),
                                         geometry.invert_transform(instr_from_wrist))
        # tracking noise: 0.3 mm on the tip, 0.3 degrees on the axis and roll
        noise = geometry.make_transform(geometry.axis_angle_to_rotation(rng.normal(size=3),
                                                                        math.radians(0.3) * abs(rng.normal())),
                                        rng.normal(scale=0.3, size=3))
        measured = us_from_instr @ noise
        if rng.random() < 0.3:  # a misidentified marker: the tip jumps 5-15 mm along the shaft (z of instr)
            shift = rng.uniform(5, 15)
            measured = measured @ geometry.make_transform(translation_mm=np.array([0.0, 0.0, shift
                                                                                     * rng.choice([-1, 1])]))
            outliers += 1
            # within 3 sigma_t = 5.4 mm of the mean (give or take 1 mm of tracking noise): indistinguishable
            inside_gate += shift < f.gate_t_mm + 1.0
        est = f.add_pose(measured, instr_from_wrist, wrist_from_robot)
    assert 45 <= outliers <= 75
    assert inside_gate <= 10
    assert est.cluster_size <= n - outliers + inside_gate  # no outlier beyond the gate joined the winner
    assert est.cluster_size >= 0.9 * (n - outliers)
    assert np.linalg.norm(est.translation_mm - TRUE[:3, 3]) < 0.5
    assert math.degrees(geometry.rotation_angle_rad(est.robot_from_us[:3, :3], TRUE[:3, :3])) < 0.5


def test_running_sums_match_the_means_recomputed_over_the_window():
    """Clusters keep running sums (O(1) per sample); they must equal Eqs. 4.10-4.11 over the held samples."""
    from echoguide import geometry
    from echoguide.robot.registration import RegistrationFilter

    rng = np.random.default_rng(4)
    R0 = geometry.axis_angle_to_rotation(np.array([0.0, 0.6, 0.8]), 0.7)
    window = 25
    filt = RegistrationFilter(window=window)
    ts, qs = [], []
    for k in range(400):  # a slowly drifting registration, many window turnovers
        t = np.array([10.0, -5.0, 20.0]) + 0.01 * k * np.array([0.6, 0.0, 0.8]) + rng.normal(0, 0.5, 3)
        R = geometry.axis_angle_to_rotation(rng.normal(size=3) / 1.7, np.radians(rng.normal(0, 0.5))) @ R0
        est = filt.add(geometry.make_transform(R, t))
        ts.append(t)
        qs.append(geometry.rotation_to_quaternion(R))
    assert est.cluster_size == window
    t_ref = np.mean(ts[-window:], axis=0)
    q_ref = geometry.average_quaternions(np.array(qs[-window:]))
    assert np.allclose(est.translation_mm, t_ref, atol=1e-9)
    assert geometry.quaternion_angle_rad(est.quaternion, q_ref) < 1e-9
    spread = np.sqrt(np.mean(np.sum((np.array(ts[-window:]) - t_ref) ** 2, axis=1)))
    assert est.spread_mm == pytest.approx(spread, rel=1e-9)
    ang = np.array([geometry.quaternion_angle_rad(q, q_ref) for q in qs[-window:]])
    assert est.spread_deg == pytest.approx(np.degrees(np.sqrt(np.mean(ang ** 2))), rel=0.01)  # small angles


# ---------------------------------------------------------------- TrajectoryRegistrationFilter

from echoguide.robot import TrajectoryRegistrationFilter  # noqa: E402


def _servo_samples(rng, n, *, roll_bias_deg=10.0, drift_mm_s=(0.0, 0.0, 0.0), amplitude_mm=2.5, rate_hz=25.0,
                   tip_noise_mm=0.15, axis_noise_deg=0.5, roll_noise_deg=3.0, outlier_every=0):
    """Tracked poses of a tip moving with a beating target, as the servo sees them.

    The tip moves +-``amplitude_mm`` along a direction 25 degrees off the shaft (the tank rig), at 1 Hz;
    the tracker's roll is biased by ``roll_bias_deg``; the probe drifts at ``drift_mm_s`` (us frame).
    Yields (t_s, us_from_instr measured, wrist_from_robot, true robot_from_us at t_s).
    """
    d = np.array([-math.cos(math.radians(25.0)), 0.0, -math.sin(math.radians(25.0))])
    motion = np.array([1.0, 0.0, 0.0])
    for i in range(n):
        t = i / rate_hz
        T_true = TRUE @ geometry.make_transform(None, np.asarray(drift_mm_s) * t)
        tip = np.array([0.0, 0.0, 50.0]) + amplitude_mm * math.sin(2 * math.pi * t) * motion
        axis = geometry.axis_angle_to_rotation(np.array([0, 1.0, 0]), 0.03 * math.sin(t)) @ d
        us_true = geometry.frame_from_axis(tip, axis, 0.4)
        robot_from_instr = T_true @ us_true
        wobble = geometry.axis_angle_to_rotation(rng.normal(size=3), math.radians(axis_noise_deg) * abs(rng.normal()))
        tip_meas = tip + rng.normal(scale=tip_noise_mm, size=3)
        if outlier_every and i % outlier_every == outlier_every - 1:
            tip_meas = tip_meas + 8.0 * axis  # a misidentified tip marker, 8 mm up the shaft
        roll = 0.4 + math.radians(roll_bias_deg + roll_noise_deg * rng.normal())
        us_meas = geometry.frame_from_axis(tip_meas, wobble @ axis, roll)
        yield t, us_meas, geometry.invert_transform(robot_from_instr), T_true


def _errors(T, T_true, p=np.array([0.0, 0.0, 50.0]), radius_mm=20.0):
    """Rotation error (deg) and the largest position error over a 20 mm ball's axes around p (mm)."""
    pts = p + radius_mm * np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    pos = np.linalg.norm(geometry.apply_transform(T, pts) - geometry.apply_transform(T_true, pts), axis=1).max()
    return math.degrees(geometry.rotation_angle_rad(T[:3, :3], T_true[:3, :3])), float(pos)


def test_trajectory_registration_is_free_of_the_roll_bias_that_biases_eq_4_2():
    rng = np.random.default_rng(3)
    thesis, traj = RegistrationFilter(), TrajectoryRegistrationFilter()
    for t, us, w, T_true in _servo_samples(rng, 250, roll_bias_deg=10.0):
        e_thesis = thesis.add_pose(us, np.eye(4), w)
        e_traj = traj.add_pose(us, np.eye(4), w, t_s=t)
    deg_thesis, _ = _errors(e_thesis.robot_from_us, T_true)
    deg, mm = _errors(e_traj.robot_from_us, T_true)
    assert deg_thesis > 7.0  # the thesis' estimate inherits the roll bias (about the shaft axis)
    # 200 samples of 0.15 mm tip noise on a +-2.5 mm stroke 25 degrees off the shaft: ~0.3 degrees expected
    assert deg < 1.0 and mm < 0.5
    assert traj.window_s == 8.0  # README: "over an 8 s window" (the default the servo experiment uses)
    assert e_traj.cluster_sizes == (200, 0) and len(traj) == 200  # the 8 s window: 200 samples at 25 Hz
    assert geometry.is_rigid(e_traj.robot_from_us)


def test_trajectory_registration_follows_a_drifting_probe():
    rng = np.random.default_rng(4)
    drift = (0.6, 0.0, 0.8)  # 1 mm/s
    worst = {True: 0.0, False: 0.0}
    for model_drift in (True, False):
        f = TrajectoryRegistrationFilter(drift=model_drift)
        for t, us, w, T_true in _servo_samples(rng, 500, drift_mm_s=drift):
            est = f.add_pose(us, np.eye(4), w, t_s=t)
            if t >= 3.0:
                worst[model_drift] = max(worst[model_drift], _errors(est.robot_from_us, T_true)[1])
    assert worst[True] < 1.0  # within 1 mm of the truth over a 20 mm ball, from 3 s on
    assert worst[False] > 2.0  # a window mean lags the drift by about half the window (4 mm)


def test_trajectory_registration_drops_misidentified_tips():
    rng = np.random.default_rng(5)
    f = TrajectoryRegistrationFilter()
    for t, us, w, T_true in _servo_samples(rng, 250, outlier_every=6):
        est = f.add_pose(us, np.eye(4), w, t_s=t)
    inliers, outliers = est.cluster_sizes
    assert outliers >= 33 and inliers >= 160  # 33 of the 200 in the window are 8 mm off
    deg, mm = _errors(est.robot_from_us, T_true)
    assert deg < 1.0 and mm < 0.5


def test_trajectory_registration_falls_back_on_the_pose_rotation_without_motion():
    rng = np.random.default_rng(6)
    thesis, traj = RegistrationFilter(window=200), TrajectoryRegistrationFilter()
    for t, us, w, T_true in _servo_samples(rng, 250, amplitude_mm=0.0, roll_bias_deg=0.0):
        e_thesis = thesis.add_pose(us, np.eye(4), w)
        e_traj = traj.add_pose(us, np.eye(4), w, t_s=t)
    # a still tip leaves the rotation about the shaft to the prior (the thesis' mean, unbiased here) and to the
    # shaft's own +-1.7 degree wobble: no worse than the thesis' estimate
    deg_thesis, deg = _errors(e_thesis.robot_from_us, T_true)[0], _errors(e_traj.robot_from_us, T_true)[0]
    assert deg < max(1.0, deg_thesis + 0.3)


def test_trajectory_registration_rejects_bad_input():
    with pytest.raises(ValueError, match="window_s"):
        TrajectoryRegistrationFilter(window_s=0.0)
    with pytest.raises(ValueError, match="max_samples"):
        TrajectoryRegistrationFilter(max_samples=2)
    f = TrajectoryRegistrationFilter()
    with pytest.raises(ValueError, match="no registration samples"):
        f.estimate()
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        f.add_pose(bad, np.eye(4), np.eye(4), t_s=0.0)
    f.add_pose(np.eye(4), np.eye(4), np.eye(4), t_s=1.0)
    with pytest.raises(ValueError, match="time order"):
        f.add_pose(np.eye(4), np.eye(4), np.eye(4), t_s=0.5)
    with pytest.raises(ValueError, match="finite"):
        f.add_pose(np.eye(4), np.eye(4), np.eye(4), t_s=math.nan)
    assert len(f) == 1
    f.reset()
    assert len(f) == 0
