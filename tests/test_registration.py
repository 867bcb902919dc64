import numpy as np
import pytest
from hypothesis import given, strategies as st

from pipelines import geometry as g
from pipelines.errors import RegistrationError
from pipelines.registration import (METHODS, register_affine, register_points, register_rigid, register_rigid_horn,
                                    register_similarity)

from conftest import random_rotation, random_transform


def cloud(rng, n, spread=0.1):
    return rng.uniform(-spread, spread, (n, 3)) + rng.uniform(-1, 1, 3)


def random_affine(rng):
    M = random_rotation(rng) @ np.diag(rng.uniform(0.7, 1.4, 3)) @ (np.eye(3) + np.triu(rng.uniform(-0.2, 0.2, (3, 3)), 1))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = M, rng.uniform(-1, 1, 3)
    return T


@given(st.integers(0, 10_000), st.integers(4, 60), st.sampled_from(list(METHODS)))
def test_every_method_recovers_a_rigid_map_exactly(seed, n, method):
    rng = np.random.default_rng(seed)
    T = random_transform(rng)
    a = cloud(rng, n)
    res = register_points(a, g.transform_points(T, a), method)
    assert np.abs(res.matrix - T).max() < 1e-9
    assert res.fre_rms < 1e-9


@given(st.integers(0, 10_000), st.integers(4, 60))
def test_affine_and_similarity_recover_their_maps(seed, n):
    rng = np.random.default_rng(seed)
    a = cloud(rng, n)
    A = random_affine(rng)
    assert np.abs(register_affine(a, g.transform_points(A, a)).matrix - A).max() < 1e-9
    S = random_transform(rng)
    s = rng.uniform(0.2, 5)
    S[:3, :3] *= s
    res = register_similarity(a, g.transform_points(S, a))
    assert np.abs(res.matrix - S).max() < 1e-9 and abs(res.scale - s) < 1e-9


def test_affine_recovers_shear_that_rigid_cannot(rng):
    a = cloud(rng, 50)
    A = random_affine(rng)
    b = g.transform_points(A, a)
    aff, rig = register_affine(a, b), register_rigid(a, b)
    assert aff.fre_rms < 1e-12 and rig.fre_rms > 1e-3
    d = aff.decomposition
    # the decomposition rebuilds M: Q · diag(scales) · S, with Q a rotation (no reflection here)
    S = np.eye(3)
    S[0, 1], S[0, 2], S[1, 2] = d.shear
    Q = aff.matrix[:3, :3] @ np.linalg.inv(np.diag(d.scales) @ S)
    assert np.allclose(Q.T @ Q, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(Q), 1)
    assert np.allclose(d.principal_scales, np.linalg.svd(A[:3, :3], compute_uv=False))
    assert np.allclose(d.rotation, g.nearest_rotation(A[:3, :3]))


def test_known_scale_and_shear_are_reported():
    K = np.array([[1.02, 0.01, 0.0], [0, 0.98, -0.02], [0, 0, 1.0]])
    R = g.so3_exp([0.2, -0.4, 0.9])
    rng = np.random.default_rng(3)
    a = cloud(rng, 30)
    d = register_affine(a, a @ (R @ K).T).decomposition
    assert np.allclose(d.scales, np.diag(K)) and np.allclose(d.shear, [0.01 / 1.02, 0, -0.02 / 0.98])


def test_affine_equals_normal_equations(rng):
    a = cloud(rng, 40)
    b = g.transform_points(random_affine(rng), a) + rng.normal(0, 1e-3, (40, 3))
    w = rng.uniform(0.2, 3, 40)
    at = np.c_[a, np.ones(40)]
    bt = np.c_[b, np.ones(40)]
    T_ne = (bt.T * w) @ at @ np.linalg.inv((at.T * w) @ at)          # Cashbaugh–Kitts normal equations
    assert np.abs(register_affine(a, b, w).matrix - T_ne).max() < 1e-9


def test_horn_equals_svd_on_noisy_data(rng):
    for _ in range(20):
        a = cloud(rng, 12)
        b = g.transform_points(random_transform(rng), a) + rng.normal(0, 5e-3, (12, 3))
        w = rng.uniform(0.5, 2, 12)
        assert np.abs(register_rigid(a, b, w).matrix - register_rigid_horn(a, b, w).matrix).max() < 1e-10


def test_weights_zero_drops_a_point(rng):
    a = cloud(rng, 10)
    b = g.transform_points(random_transform(rng), a) + rng.normal(0, 1e-3, (10, 3))
    b[3] += 0.05
    w = np.ones(10)
    w[3] = 0
    for method in METHODS:
        kept = np.arange(10) != 3
        assert np.allclose(register_points(a, b, method, w).matrix, register_points(a[kept], b[kept], method).matrix,
                           atol=1e-12)


def test_reflection_guard(rng):
    a = cloud(rng, 10)
    mirrored = a * [1, 1, -1]
    for fn in (register_rigid, register_rigid_horn, register_similarity):
        R = fn(a, mirrored).matrix[:3, :3]
        assert np.linalg.det(R) > 0


def test_affine_projects_to_rigid(rng):
    a = cloud(rng, 30)
    T = random_transform(rng)
    b = g.transform_points(T, a)
    assert np.allclose(register_affine(a, b).to_rigid(), T, atol=1e-9)
    # a slightly scaled map projects to the rotation with the centroids kept together
    A = T.copy()
    A[:3, :3] *= 1.01
    proj = register_affine(a, g.transform_points(A, a)).to_rigid()
    assert g.rotation_angle(proj[:3, :3].T @ T[:3, :3]) < 1e-9
    assert np.allclose(g.transform_points(proj, a.mean(0)), g.transform_points(A, a.mean(0)))


@pytest.mark.parametrize("method, src, message", [
    ("affine", np.eye(3), "at least 4 points"),
    ("affine", np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)], "coplanar"),
    ("rigid", np.eye(3)[:2], "at least 3 points"),
    ("rigid", np.outer(np.arange(6.0), [1, 2, 3]), "collinear"),
    ("horn", np.outer(np.arange(6.0), [1, 2, 3]), "collinear"),
    ("similarity", np.ones((5, 3)), "all at one location"),
    ("affine", np.outer(np.arange(6.0), [1, 2, 3]), "collinear"),
])
def test_degenerate_geometry_raises(method, src, message):
    with pytest.raises(RegistrationError, match=message):
        register_points(src, src + 1.0, method)


def test_bad_input_raises():
    a = np.random.default_rng(1).normal(size=(6, 3))
    with pytest.raises(RegistrationError, match="differ in length"):
        register_rigid(a, a[:5])
    with pytest.raises(RegistrationError, match=r"\(N, 3\)"):
        register_rigid(a[:, :2], a[:, :2])
    b = a.copy()
    b[4, 1] = np.nan
    with pytest.raises(RegistrationError, match=r"NaN or infinity in point\(s\) \[4\]"):
        register_affine(a, b)
    with pytest.raises(RegistrationError, match="non-negative"):
        register_rigid(a, a, weights=-np.ones(6))
    with pytest.raises(RegistrationError, match="unknown method"):
        register_points(a, a, "projective")
    with pytest.raises(RegistrationError, match="destination points are collinear"):
        register_rigid(a, np.outer(np.arange(6.0), [1, 0, 0]))


def test_result_record(rng):
    a = cloud(rng, 8)
    rec = register_affine(a, a + 0.1).to_record("tracker", "haptic")
    assert rec.transform_type == "affine" and rec.n_samples == 8 and "scales" in rec.extra["decomposition"]
    assert rec.residuals["fre_rms_m"] < 1e-12


@pytest.mark.parametrize("method", ["rigid", "horn", "similarity", "affine"])
def test_points_collinear_to_rounding_precision_are_refused(method, rng):
    """Ten points on a 37 mm line written with 9 decimals: collinear within 1 nm, so the rotation
    about the line is rounding noise; refused with the condition number named."""
    line = np.outer(np.linspace(0, 0.037, 10), [0.6, 0.8, 0.0]) + [0.1, 0.2, 0.3]
    src = np.round(line + rng.normal(0, 1e-9, line.shape), 9)
    dst = np.round(g.transform_points(random_transform(rng), src), 9)
    with pytest.raises(RegistrationError, match=r"collinear: condition number [\d.e+]+ > 1e\+06"):
        register_points(src, dst, method)


def test_absurd_coordinates_are_refused(rng):
    src = rng.uniform(-0.05, 0.05, (8, 3))
    dst = src.copy()
    dst[3, 1] = 1e300
    for method in ("rigid", "affine"):
        with pytest.raises(RegistrationError, match=r"beyond 10000 m in point\(s\) \[3\].*units: mm"):
            register_points(src, dst, method)
