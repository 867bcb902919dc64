import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation, Slerp

from pipelines import geometry as g
from pipelines.errors import GeometryError

from conftest import random_rotation, random_transform

quats = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1).map(
    lambda q: q / np.linalg.norm(q))
vec3 = arrays(np.float64, 3, elements=st.floats(-2, 2))


@given(quats)
def test_quaternion_matrix_round_trip(q):
    R = g.quat_to_matrix(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    q2 = g.matrix_to_quat(R)
    assert q2[3] >= 0
    assert np.allclose(q2, q if q[3] >= 0 else -q, atol=1e-9) or np.isclose(abs(q[3]), 0, atol=1e-9)
    assert np.allclose(g.quat_to_matrix(q2), R, atol=1e-12)


def test_quaternion_is_xyzw_hamilton():
    # 90° about z: x → y. xyzw = (0, 0, sin45, cos45)
    R = g.quat_to_matrix([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


@given(quats, vec3, quats, vec3)
def test_transform_round_trips(q1, t1, q2, t2):
    T1, T2 = g.pose_to_transform(t1, q1), g.pose_to_transform(t2, q2)
    assert np.allclose(T1 @ g.invert_transform(T1), np.eye(4), atol=1e-12)
    assert np.allclose(g.invert_transform(g.compose(T1, T2)), g.compose(g.invert_transform(T2),
                                                                        g.invert_transform(T1)), atol=1e-12)
    t, q = g.transform_to_pose(T1)
    assert np.allclose(g.pose_to_transform(t, q), T1, atol=1e-12)
    p = np.array([0.1, -0.2, 0.3])
    assert np.allclose(g.transform_points(g.compose(T1, T2), p), g.transform_points(T1, g.transform_points(T2, p)))


def test_batched_operations_match_single(rng):
    Ts = np.array([random_transform(rng) for _ in range(5)])
    inv = g.invert_transform(Ts)
    for i in range(5):
        assert np.allclose(inv[i], np.linalg.inv(Ts[i]), atol=1e-12)
    t, q = g.transform_to_pose(Ts)
    assert t.shape == (5, 3) and q.shape == (5, 4)
    assert np.allclose(g.pose_to_transform(t, q), Ts, atol=1e-12)


def test_check_rotation_rejects_and_repairs(rng):
    R = random_rotation(rng)
    with pytest.raises(GeometryError, match="NaN"):
        g.check_rotation(np.full((3, 3), np.nan))
    with pytest.raises(GeometryError, match="not orthonormal"):
        g.check_rotation(R * 1.01)
    with pytest.raises(GeometryError, match="reflection"):
        g.check_rotation(R @ np.diag([1, 1, -1]))
    with pytest.raises(GeometryError, match="shape"):
        g.check_rotation(np.eye(4))
    fixed = g.check_rotation(R + 1e-6 * rng.normal(size=(3, 3)))
    assert np.abs(fixed.T @ fixed - np.eye(3)).max() < 1e-14
    assert g.rotation_angle(fixed.T @ R) < 1e-5


def test_check_quaternion_rejects_and_normalises():
    with pytest.raises(GeometryError, match="not a unit quaternion"):
        g.check_quaternion([0, 0, 0, 1.1])
    with pytest.raises(GeometryError, match="NaN"):
        g.check_quaternion([0, 0, np.nan, 1])
    q = g.check_quaternion([0, 0, 0, 1.0004])
    assert np.isclose(np.linalg.norm(q), 1.0, atol=1e-15)


def test_check_transform_last_row():
    T = np.eye(4)
    T[3, 0] = 0.1
    with pytest.raises(GeometryError, match="last row"):
        g.check_transform(T)


def test_nearest_rotation_polar(rng):
    R = random_rotation(rng)
    A = rng.normal(size=(3, 3))
    S = A @ A.T + 3 * np.eye(3)                      # symmetric positive definite
    assert np.allclose(g.nearest_rotation(R @ S), R, atol=1e-12)
    M = R @ np.diag([1, 1, -1])                      # a reflection: the fix keeps det = +1
    N = g.nearest_rotation(M)
    assert np.isclose(np.linalg.det(N), 1.0)
    # it is the closest proper rotation: no random rotation is closer
    best = np.linalg.norm(N - M)
    assert all(np.linalg.norm(random_rotation(rng) - M) >= best - 1e-12 for _ in range(200))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-7, np.pi])
def test_rotation_angle_accuracy(angle, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    assert abs(g.rotation_angle(R) - angle) < 1e-9


def test_pose_error(rng):
    T = random_transform(rng)
    d = np.array([0.003, -0.004, 0.0])
    T2 = g.compose(T, g.make_transform(Rotation.from_rotvec([0, 0.01, 0]).as_matrix()))
    T2[:3, 3] += d
    dt, dr = g.pose_error(T, T2)
    assert np.isclose(dt, 0.005) and np.isclose(dr, 0.01)


def test_markley_average_matches_scipy_and_ignores_sign(rng):
    base = Rotation.from_rotvec([0.3, -0.2, 1.0])
    rots = base * Rotation.from_rotvec(rng.normal(0, 0.2, (50, 3)))
    q = rots.as_quat()
    q[::3] *= -1                                      # sign flips must not matter
    w = rng.uniform(0.1, 2, 50)
    avg = g.average_quaternions(q, w)
    ref = rots.mean(weights=w).as_quat()
    assert g.rotation_angle(g.quat_to_matrix(avg).T @ g.quat_to_matrix(ref)) < 1e-9
    # symmetric pair about a rotation averages to it exactly
    d = Rotation.from_rotvec([0, 0, 0.4])
    pair = np.array([(base * d).as_quat(), (base * d.inv()).as_quat()])
    assert g.rotation_angle(g.quat_to_matrix(g.average_quaternions(pair)).T @ base.as_matrix()) < 1e-12


def test_slerp_constant_speed_and_shortest_arc():
    q0 = Rotation.from_rotvec([0, 0, 0.2]).as_quat()
    q1 = Rotation.from_rotvec([0, 0, 1.4]).as_quat()
    for u in (0, 0.25, 0.5, 1):
        q = g.slerp_quaternions(q0, -q1, u)          # the sign of q1 must not change the path
        assert np.isclose(g.rotation_angle(g.quat_to_matrix(q)), 0.2 + 1.2 * u)


def test_interpolate_poses_matches_scipy_slerp(rng):
    times = np.cumsum(rng.uniform(0.005, 0.02, 20))
    Ts = np.array([random_transform(rng) for _ in range(20)])
    tq = rng.uniform(times[0], times[-1], 100)
    out = g.interpolate_poses(times, Ts, tq)
    ref = Slerp(times, Rotation.from_matrix(Ts[:, :3, :3]))(tq).as_matrix()
    assert np.allclose(out[:, :3, :3], ref, atol=1e-9)
    for k in range(3):
        assert np.allclose(out[:, k, 3], np.interp(tq, times, Ts[:, k, 3]), atol=1e-12)
    assert np.allclose(g.interpolate_poses(times, Ts, times), Ts, atol=1e-12)
    with pytest.raises(GeometryError, match="must lie in"):
        g.interpolate_poses(times, Ts, [times[-1] + 0.1])
    with pytest.raises(GeometryError, match="strictly increasing"):
        g.interpolate_poses(times[::-1], Ts, [times[3]])


def test_perturbation_convention(rng):
    T = random_transform(rng)
    d = rng.normal(0, 0.01, 6)
    Tp = g.perturb(T, d)
    assert np.allclose(Tp[:3, 3], T[:3, 3] + d[:3])
    assert np.allclose(Tp[:3, :3], Rotation.from_rotvec(d[3:]).as_matrix() @ T[:3, :3])
    assert np.allclose(g.pose_delta(Tp, T), d, atol=1e-12)
    assert np.allclose(g.skew([1, 2, 3]) @ [4, 5, 6], np.cross([1, 2, 3], [4, 5, 6]))


def test_pose_covariance_from_per_axis_sigmas():
    C = g.pose_covariance([1e-3, 2e-3, 3e-3], 0.01)
    assert np.array_equal(np.diag(C), [1e-6, 4e-6, 9e-6, 1e-4, 1e-4, 1e-4]) and np.count_nonzero(C - np.diag(np.diag(C))) == 0
