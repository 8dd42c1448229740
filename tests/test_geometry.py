"""Tests for echoguide.geometry: transforms, quaternions, line angles, roll frames.

Reference values come from closed forms (Rodrigues' formula, exact 180-degree
rotations ``2 n n^T - I``) and from scipy's Rotation, an independent
implementation of the Hamilton/active convention.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echoguide import geometry as g

RNG_SEED = 20240611


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


def rodrigues(axis, angle):
    """Independent reference: R = I + sin(a) K + (1 - cos(a)) K^2."""
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_rotations(rng, n):
    axes = rng.normal(size=(n, 3))
    angles = rng.uniform(0, np.pi, size=n)
    return np.array([rodrigues(a, t) for a, t in zip(axes, angles)])


def random_rigid(rng):
    return g.make_transform(random_rotations(rng, 1)[0], rng.uniform(-50, 50, 3))


def scipy_wxyz(R):
    xyzw = Rotation.from_matrix(R).as_quat()
    return np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)


# --------------------------------------------------------------------------
# quaternion <-> rotation
# --------------------------------------------------------------------------


def test_quaternion_to_rotation_matches_scipy_hamilton_active(rng):
    q = rng.normal(size=(50, 4))
    R = g.quaternion_to_rotation(q)
    expected = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).as_matrix()
    np.testing.assert_allclose(R, expected, atol=1e-14)


def test_quaternion_sign_convention_small_rotation_about_z():
    # Active rotation by +0.3 rad about +z has a positive z component
    # (thesis Eq. 4.7 would give the conjugate).
    q = g.rotation_to_quaternion(rodrigues([0, 0, 1], 0.3))
    np.testing.assert_allclose(q, [np.cos(0.15), 0, 0, np.sin(0.15)], atol=1e-15)


def test_rotation_quaternion_rotation_round_trip_random(rng):
    R = random_rotations(rng, 200)
    q = g.rotation_to_quaternion(R)
    assert q.shape == (200, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(g.quaternion_to_rotation(q), R, atol=1e-14)
    # Same rotation as scipy's conversion, up to sign.
    np.testing.assert_allclose(np.abs(np.sum(q * scipy_wxyz(R), axis=-1)), 1.0, atol=1e-14)


@pytest.mark.parametrize("axis", [
    (1, 0, 0), (0, 1, 0), (0, 0, 1),
    (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, -1, 0), (1, 1, 1), (-1, 2, -3),
])
def test_exact_180_degree_rotations(axis):
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    R = 2.0 * np.outer(n, n) - np.eye(3)  # exact half-turn about n
    q = g.rotation_to_quaternion(R)
    assert abs(q[0]) < 1e-15
    np.testing.assert_allclose(np.abs(q[1:] @ n), 1.0, atol=1e-15)
    np.testing.assert_allclose(g.quaternion_to_rotation(q), R, atol=1e-15)
    # Canonical sign at w == 0: first non-zero vector component positive.
    first = q[1:][np.nonzero(np.abs(q[1:]) > 1e-12)[0][0]]
    assert first > 0


def test_near_180_degree_rotation_is_accurate():
    for angle in (np.pi - 1e-9, np.pi - 1e-6):
        R = rodrigues([0.3, -0.5, 0.8], angle)
        np.testing.assert_allclose(g.quaternion_to_rotation(g.rotation_to_quaternion(R)), R, atol=1e-14)


def test_quaternion_rotation_quaternion_up_to_sign(rng):
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[:10, 0] = -np.abs(q[:10, 0])  # include negative scalar parts
    back = g.rotation_to_quaternion(g.quaternion_to_rotation(q))
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-14)
    assert np.all(back[:, 0] >= 0)


def test_quaternion_to_rotation_normalises_input():
    q = np.array([2.0, 0.0, 0.0, 2.0])
    np.testing.assert_allclose(g.quaternion_to_rotation(q), rodrigues([0, 0, 1], np.pi / 2), atol=1e-15)


def test_quaternion_multiply_matches_matrix_product(rng):
    q1 = rng.normal(size=(20, 4))
    q2 = rng.normal(size=(20, 4))
    lhs = g.quaternion_to_rotation(g.quaternion_multiply(q1, q2))
    rhs = g.quaternion_to_rotation(q1) @ g.quaternion_to_rotation(q2)
    np.testing.assert_allclose(lhs, rhs, atol=1e-14)


def test_quaternion_conjugate_is_inverse(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    np.testing.assert_allclose(g.quaternion_multiply(q, g.quaternion_conjugate(q)), [1, 0, 0, 0], atol=1e-15)


def test_axis_angle_to_rotation_matches_rodrigues(rng):
    for _ in range(20):
        axis = rng.normal(size=3)
        angle = rng.uniform(-2 * np.pi, 2 * np.pi)
        np.testing.assert_allclose(g.axis_angle_to_rotation(axis, angle), rodrigues(axis, angle), atol=1e-14)


def test_axis_angle_to_rotation_batch():
    R = g.axis_angle_to_rotation([[1, 0, 0], [0, 1, 0], [0, 0, 1]], [0.1, 0.2, 0.3])
    assert R.shape == (3, 3, 3)
    np.testing.assert_allclose(R[2], rodrigues([0, 0, 1], 0.3), atol=1e-15)


# --------------------------------------------------------------------------
# angles between rotations
# --------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.5, 2.0, np.pi - 1e-6, np.pi])
def test_quaternion_angle_matches_axis_angle(angle):
    axis = np.array([0.2, -0.7, 0.4])
    axis /= np.linalg.norm(axis)
    q_base = g.rotation_to_quaternion(rodrigues([1, 2, 3], 0.8))
    q_rel = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    q2 = g.quaternion_multiply(q_base, q_rel)
    for other in (q2, -q2, 3.0 * q2):  # sign and scale do not matter
        got = g.quaternion_angle_rad(q_base, other)
        assert got == pytest.approx(angle, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-5, 0.3, 3.0, np.pi - 1e-7])
def test_rotation_angle_matches_axis_angle(angle):
    R_a = rodrigues([1, -1, 2], 1.1)
    R_b = R_a @ rodrigues([0.5, 0.1, -0.3], angle)
    assert g.rotation_angle_rad(R_a, R_b) == pytest.approx(angle, rel=1e-8, abs=1e-15)


def test_angles_batch_shapes(rng):
    R = random_rotations(rng, 6)
    assert g.rotation_angle_rad(R, R[::-1]).shape == (6,)
    q = g.rotation_to_quaternion(R)
    assert g.quaternion_angle_rad(q, q[0]).shape == (6,)


# --------------------------------------------------------------------------
# averaging (Eq. 4.11)
# --------------------------------------------------------------------------


def test_average_of_symmetric_spread_with_mixed_signs_is_exact(rng):
    q0 = g.rotation_to_quaternion(rodrigues([0.3, 0.9, -0.2], 1.2))
    samples = []
    for _ in range(10):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        half = np.radians(rng.uniform(0.5, 3.0)) / 2
        for sign in (1, -1):
            dq = np.concatenate([[np.cos(half)], sign * np.sin(half) * axis])
            samples.append(g.quaternion_multiply(q0, dq))
    samples = np.array(samples)
    flips = rng.choice([-1.0, 1.0], size=len(samples))
    flips[0] = -1.0  # the reference itself is on the "wrong" hemisphere
    mean = g.average_quaternions(samples * flips[:, None])
    assert g.quaternion_angle_rad(mean, q0) < 1e-12
    # Weighted: pairs share a weight, so the mean is still exactly q0.
    weights = np.repeat(rng.uniform(0.1, 2.0, size=10), 2)
    mean_w = g.average_quaternions(samples * flips[:, None], weights)
    assert g.quaternion_angle_rad(mean_w, q0) < 1e-12


def test_average_close_to_scipy_mean_for_small_spread(rng):
    q0 = g.rotation_to_quaternion(rodrigues([1, 0, 1], 0.4))
    small = Rotation.from_rotvec(rng.normal(scale=np.radians(1.5), size=(30, 3))).as_matrix()
    R = g.quaternion_to_rotation(q0) @ small
    q = g.rotation_to_quaternion(R) * rng.choice([-1.0, 1.0], size=(30, 1))
    mean = g.average_quaternions(q)
    reference = scipy_wxyz(Rotation.from_matrix(R).mean().as_matrix())
    assert g.quaternion_angle_rad(mean, reference) < 1e-5


def test_average_reference_is_largest_weight():
    q_a = np.array([1.0, 0.0, 0.0, 0.0])
    q_b = -g.rotation_to_quaternion(rodrigues([0, 0, 1], 0.1))
    mean = g.average_quaternions([q_a, q_b], weights=[0.0, 1.0])
    np.testing.assert_allclose(mean, q_b, atol=1e-15)  # on q_b's hemisphere


def test_average_errors():
    with pytest.raises(ValueError, match="at least one"):
        g.average_quaternions(np.zeros((0, 4)))
    with pytest.raises(ValueError, match=r"qs must have shape \(n, 4\)"):
        g.average_quaternions([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="weights"):
        g.average_quaternions([[1, 0, 0, 0]], weights=[-1.0])
    with pytest.raises(ValueError, match=r"weights must have shape \(2,\)"):
        g.average_quaternions([[1, 0, 0, 0], [1, 0, 0, 0]], weights=[1.0])


# --------------------------------------------------------------------------
# transforms
# --------------------------------------------------------------------------


def test_make_transform_defaults_and_values():
    np.testing.assert_array_equal(g.make_transform(), np.eye(4))
    R = rodrigues([0, 1, 0], 0.5)
    T = g.make_transform(R, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_invert_and_compose_identities(rng):
    c_from_b, b_from_a = random_rigid(rng), random_rigid(rng)
    a_from_b = g.invert_transform(b_from_a)
    np.testing.assert_allclose(g.compose(b_from_a, a_from_b), np.eye(4), atol=1e-13)
    np.testing.assert_allclose(g.compose(a_from_b, b_from_a), np.eye(4), atol=1e-13)
    np.testing.assert_allclose(g.invert_transform(a_from_b), b_from_a, atol=1e-13)
    np.testing.assert_array_equal(a_from_b[3], [0, 0, 0, 1])
    # compose(c_from_b, b_from_a) == c_from_a: applying it equals applying both in turn
    p_a = rng.uniform(-10, 10, size=(7, 3))
    c_from_a = g.compose(c_from_b, b_from_a)
    np.testing.assert_allclose(g.apply_transform(c_from_a, p_a),
                               g.apply_transform(c_from_b, g.apply_transform(b_from_a, p_a)), atol=1e-12)
    # inverse of a composition reverses the order
    np.testing.assert_allclose(g.invert_transform(c_from_a), g.compose(a_from_b, g.invert_transform(c_from_b)),
                               atol=1e-12)
    np.testing.assert_array_equal(g.compose(b_from_a), b_from_a)


def test_apply_transform_and_rotation(rng):
    T = random_rigid(rng)
    pts = rng.normal(size=(2, 5, 3))
    out = g.apply_transform(T, pts)
    assert out.shape == (2, 5, 3)
    expected = (T @ np.concatenate([pts, np.ones((2, 5, 1))], axis=-1)[..., None])[..., :3, 0]
    np.testing.assert_allclose(out, expected, atol=1e-12)
    np.testing.assert_allclose(g.apply_rotation(T, pts), pts @ T[:3, :3].T, atol=1e-12)
    # distances preserved by a rigid transform
    np.testing.assert_allclose(np.linalg.norm(out[0, 0] - out[1, 3]), np.linalg.norm(pts[0, 0] - pts[1, 3]))


def test_invert_transform_batch(rng):
    Ts = np.stack([random_rigid(rng) for _ in range(4)])
    np.testing.assert_allclose(Ts @ g.invert_transform(Ts), np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)


def test_is_rigid(rng):
    T = random_rigid(rng)
    assert g.is_rigid(T) is True
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    assert g.is_rigid(scaled) is False
    reflected = T.copy()
    reflected[:3, 0] *= -1
    assert g.is_rigid(reflected) is False
    bad_row = T.copy()
    bad_row[3, 0] = 0.1
    assert g.is_rigid(bad_row) is False
    nan = T.copy()
    nan[0, 3] = np.nan
    assert g.is_rigid(nan) is False
    np.testing.assert_array_equal(g.is_rigid(np.stack([T, scaled])), [True, False])


def test_transform_validation_errors():
    with pytest.raises(ValueError, match=r"not a rotation matrix"):
        g.make_transform(np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"det"):
        g.make_transform(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"rotation must have shape \(3, 3\), got \(4, 4\)"):
        g.make_transform(np.eye(4))
    with pytest.raises(ValueError, match=r"translation_mm must have shape \(3,\)"):
        g.make_transform(translation_mm=[1, 2])
    with pytest.raises(ValueError, match="not a rotation matrix"):
        g.invert_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"b_from_a must have shape \(4, 4\) or \(\.\.\., 4, 4\), got \(3, 3\)"):
        g.invert_transform(np.eye(3))
    with pytest.raises(ValueError, match="at least one"):
        g.compose()
    with pytest.raises(ValueError, match=r"transforms\[1\] must have shape"):
        g.compose(np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match=r"points_a must have shape \(3,\) or \(\.\.\., 3\), got \(4,\)"):
        g.apply_transform(np.eye(4), [1, 2, 3, 1])
    with pytest.raises(TypeError, match="real numbers"):
        g.apply_transform(np.eye(4), "abc")


def test_quaternion_validation_errors():
    with pytest.raises(ValueError, match=r"R must have shape \(3, 3\) or \(\.\.\., 3, 3\), got \(4, 4\)"):
        g.rotation_to_quaternion(np.eye(4))
    with pytest.raises(ValueError, match=r"q must have shape \(4,\) or \(\.\.\., 4\), got \(3,\)"):
        g.quaternion_to_rotation([1, 0, 0])
    with pytest.raises(ValueError, match="non-zero norm"):
        g.quaternion_to_rotation([0, 0, 0, 0])
    with pytest.raises(ValueError, match="non-zero norm"):
        g.quaternion_angle_rad([1, 0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError, match="axis must have non-zero norm"):
        g.axis_angle_to_rotation([0, 0, 0], 1.0)
    with pytest.raises(ValueError, match=r"q2 must have shape"):
        g.quaternion_multiply([1, 0, 0, 0], [[1, 0, 0]])


# --------------------------------------------------------------------------
# line directions (Eq. 3.10)
# --------------------------------------------------------------------------


def test_direction_from_angles_formula_and_broadcast():
    theta = np.linspace(0, 3, 4)[:, None]
    phi = np.linspace(-1.5, 1.5, 5)[None, :]
    d = g.direction_from_angles(theta, phi)
    assert d.shape == (4, 5, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(d[1, 2], [np.cos(1.0) * np.cos(0.0), np.sin(1.0), 0.0], atol=1e-15)
    np.testing.assert_allclose(g.direction_from_angles(0.3, 0.2),
                               [np.cos(0.3) * np.cos(0.2), np.sin(0.3) * np.cos(0.2), np.sin(0.2)])


def test_angles_round_trip_and_undirected_canonicalisation(rng):
    theta = rng.uniform(0, np.pi, 500)
    phi = rng.uniform(-np.pi / 2 + 1e-6, np.pi / 2 - 1e-6, 500)
    d = g.direction_from_angles(theta, phi)
    for sign in (1.0, -1.0):
        t, p = g.angles_from_direction(sign * d)
        np.testing.assert_allclose(t, theta, atol=1e-12)
        np.testing.assert_allclose(p, phi, atol=1e-12)


def test_angles_ranges_for_random_directions(rng):
    d = rng.normal(size=(1000, 3))
    t, p = g.angles_from_direction(d)
    assert np.all((t >= 0) & (t < np.pi))
    assert np.all((p >= -np.pi / 2) & (p <= np.pi / 2))
    # angles reproduce the line (up to direction)
    back = g.direction_from_angles(t, p)
    unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(back * unit, axis=-1)), 1.0, atol=1e-12)


@pytest.mark.parametrize("d, expected", [
    ((0, 0, 1), (0.0, np.pi / 2)),
    ((0, 0, -1), (0.0, np.pi / 2)),
    ((0, 0, 5), (0.0, np.pi / 2)),
    ((1, 0, 0), (0.0, 0.0)),
    ((-1, 0, 0), (0.0, 0.0)),
    ((0, 1, 0), (np.pi / 2, 0.0)),
    ((0, -1, 0), (np.pi / 2, 0.0)),
    ((-1, 0, 1), (0.0, -np.pi / 4)),
    ((-1, -0.0, 0), (0.0, 0.0)),
])
def test_angles_special_directions(d, expected):
    t, p = g.angles_from_direction(d)
    assert (t, p) == pytest.approx(expected, abs=1e-15)
    t2, p2 = g.angles_from_direction(-np.asarray(d, float))
    assert (t2, p2) == pytest.approx(expected, abs=1e-15)


def test_line_angle():
    d = np.array([0.3, -0.4, 0.8])
    assert g.line_angle_rad(d, -d) == 0.0
    assert g.line_angle_rad([1, 0, 0], [0, 0, 2]) == pytest.approx(np.pi / 2)
    tiny = 1e-9
    assert g.line_angle_rad([1, 0, 0], [np.cos(tiny), np.sin(tiny), 0]) == pytest.approx(tiny, rel=1e-6)
    assert g.line_angle_rad([1, 0, 0], [-np.cos(0.2), np.sin(0.2), 0]) == pytest.approx(0.2)


def test_direction_validation_errors():
    with pytest.raises(ValueError, match="non-zero norm"):
        g.angles_from_direction([0, 0, 0])
    with pytest.raises(ValueError, match=r"direction must have shape \(3,\) or \(\.\.\., 3\), got \(2,\)"):
        g.angles_from_direction([1, 0])
    with pytest.raises(ValueError, match="broadcast"):
        g.direction_from_angles(np.zeros(3), np.zeros(4))


# --------------------------------------------------------------------------
# roll frame
# --------------------------------------------------------------------------


def test_roll_reference_toward_transducer():
    d = np.array([1.0, 0.0, 1.0]) / np.sqrt(2)
    e1, e2 = g.roll_reference(d)
    np.testing.assert_allclose(e1, [0.5, 0, -0.5] / np.linalg.norm([0.5, 0, -0.5]), atol=1e-15)
    np.testing.assert_allclose(e2, np.cross(d, e1), atol=1e-15)
    # A horizontal instrument: e1 points straight at the transducer.
    e1, _ = g.roll_reference([0, 1, 0])
    np.testing.assert_allclose(e1, [0, 0, -1], atol=1e-15)


@pytest.mark.parametrize("d", [(0, 0, 1), (0, 0, -1), (1e-8, 0, 1), (0, -1e-9, -1)])
def test_roll_reference_parallel_to_z_uses_x(d):
    e1, e2 = g.roll_reference(d)
    unit = np.asarray(d, float) / np.linalg.norm(d)
    assert e1 @ unit == pytest.approx(0.0, abs=1e-15)
    assert e1[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(np.cross(e1, e2), unit, atol=1e-12)


def test_frame_from_axis_round_trip(rng):
    directions = np.concatenate([rng.normal(size=(40, 3)), [[0, 0, 1], [0, 0, -1], [1e-7, 0, 1], [1, 0, 0]]])
    for d in directions:
        roll = rng.uniform(0, 2 * np.pi)
        origin = rng.uniform(-30, 30, 3)
        T = g.frame_from_axis(origin, d, roll)
        assert g.is_rigid(T, tol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(np.cross(T[:3, 0], T[:3, 1]), T[:3, 2], atol=1e-12)  # right-handed
        np.testing.assert_allclose(T[:3, 2], d / np.linalg.norm(d), atol=1e-15)
        np.testing.assert_array_equal(T[:3, 3], origin)
        assert g.roll_from_frame(T) == pytest.approx(roll, abs=1e-12)


def test_roll_from_frame_range_and_batch():
    T = g.frame_from_axis(np.zeros(3), [0.2, 0.5, 0.7], np.array([0.0, 1.0, 2 * np.pi - 1e-9, -0.5]))
    assert T.shape == (4, 4, 4)
    rolls = g.roll_from_frame(T)
    assert np.all((rolls >= 0) & (rolls < 2 * np.pi))
    np.testing.assert_allclose(rolls, [0.0, 1.0, 2 * np.pi - 1e-9, 2 * np.pi - 0.5], atol=1e-12)
    # roll 0: x column is e1 (toward the transducer)
    np.testing.assert_allclose(T[0, :3, 0], g.roll_reference([0.2, 0.5, 0.7])[0], atol=1e-15)


def test_roll_validation_errors():
    with pytest.raises(ValueError, match="not a rotation"):
        g.roll_from_frame(np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"us_from_obj must have shape"):
        g.roll_from_frame(np.eye(3))
    with pytest.raises(ValueError, match="non-zero norm"):
        g.frame_from_axis([0, 0, 0], [0, 0, 0], 0.0)
