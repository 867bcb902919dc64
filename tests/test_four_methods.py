"""Lorusso, Eggert & Fisher's four closed-form rigid methods (SVD 'rigid', unit quaternions
'horn', orthonormal matrices, dual quaternions): agreement, coplanar and degenerate sets,
reflections, exact recovery. Fixed seeds, synthetic points in metres."""

import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.cli import main as cli_main
from pipelines.errors import RegistrationError
from pipelines.io import read_point_pairs, read_transform_yaml
from pipelines.registration import (METHODS, register_points, register_rigid, register_rigid_dual_quaternion,
                                    register_rigid_orthonormal)

from conftest import REPO, random_rotation, random_transform

FOUR = ("rigid", "horn", "orthonormal", "dual-quaternion")
SAMPLE = REPO / "pipelines" / "samples" / "data" / "haptic_tracker" / "pairs.csv"


def cloud(rng, n, spread=0.1):
    return rng.uniform(-spread, spread, (n, 3)) + rng.uniform(-1, 1, 3)


def rotation_gap(A, B):
    return g.rotation_angle(A[:3, :3].T @ B[:3, :3])


def test_the_four_are_registered_as_rigid():
    assert all(METHODS[m][1] == 6 for m in FOUR)
    assert METHODS["orthonormal"][0] is register_rigid_orthonormal
    assert METHODS["dual-quaternion"][0] is register_rigid_dual_quaternion


@pytest.mark.parametrize("n", [3, 4, 10, 1000])
def test_four_methods_agree_on_noisy_weighted_sets(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(5):
        a = cloud(rng, n)
        b = g.transform_points(random_transform(rng), a) + rng.normal(0, 2e-3, (n, 3))
        w = rng.uniform(0.2, 3.0, n)
        ref = register_rigid(a, b, w)
        for m in FOUR[1:]:
            res = register_points(a, b, m, w)
            assert res.method == m and res.transform_type == "rigid"
            assert rotation_gap(res.matrix, ref.matrix) < 1e-9
            assert np.abs(res.apply(a) - ref.apply(a)).max() < 1e-9
            assert abs(res.fre_rms - ref.fre_rms) < 1e-12


@pytest.mark.parametrize("method", FOUR)
@pytest.mark.parametrize("n", [3, 4, 10, 1000])
def test_noise_free_recovery_is_exact(method, n):
    rng = np.random.default_rng(7 * n)
    a = cloud(rng, n)
    T = random_transform(rng)
    res = register_points(a, g.transform_points(T, a), method, rng.uniform(0.5, 2.0, n))
    assert rotation_gap(res.matrix, T) < 1e-12
    assert np.abs(res.apply(a) - g.transform_points(T, a)).max() < 1e-12
    assert res.fre_rms < 1e-12


@pytest.mark.parametrize("method", FOUR)
def test_coplanar_sets_give_the_rotation(method):
    """Rank-2 cross-covariance: the orthonormal method's correction term, the SVD's det guard,
    and both quaternion eigenproblems must all give the true rotation, for planes in any pose,
    including one whose normal the rotation turns by 90° (u₃·v₃ = 0 in HHN's form)."""
    rng = np.random.default_rng(11)
    normal_turned = g.make_transform(g.so3_exp([np.pi / 2, 0, 0]), [0.1, -0.2, 0.3])   # z-plane → y-plane
    for T in [normal_turned] + [random_transform(rng) for _ in range(10)]:
        flat = np.c_[rng.uniform(-0.05, 0.05, (12, 2)), np.zeros(12)]
        a = flat @ random_rotation(rng).T + rng.uniform(-0.5, 0.5, 3)
        res = register_points(a, g.transform_points(T, a), method)
        assert rotation_gap(res.matrix, T) < 1e-12 and np.abs(res.matrix - T).max() < 1e-12
    # noisy coplanar points: still the SVD's answer
    a = np.c_[rng.uniform(-0.05, 0.05, (30, 2)), np.zeros(30)]
    b = g.transform_points(random_transform(rng), a) + rng.normal(0, 1e-3, (30, 3))
    assert rotation_gap(register_points(a, b, method).matrix, register_rigid(a, b).matrix) < 1e-9


@pytest.mark.parametrize("method", FOUR)
def test_reflections_are_never_returned(method):
    rng = np.random.default_rng(5)
    for mirror in ([1, 1, -1], [-1, 1, 1]):
        a = cloud(rng, 10)
        res = register_points(a, a * mirror, method)                  # det M < 0: the best fit is a mirror
        R = res.matrix[:3, :3]
        assert abs(np.linalg.det(R) - 1) < 1e-12 and np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert rotation_gap(res.matrix, register_rigid(a, a * mirror).matrix) < 1e-9
    for _ in range(20):                                               # very noisy data: det R stays +1
        a = cloud(rng, 4, spread=0.01)
        res = register_points(a, g.transform_points(random_transform(rng), a) + rng.normal(0, 0.02, (4, 3)), method)
        assert abs(np.linalg.det(res.matrix[:3, :3]) - 1) < 1e-12


@pytest.mark.parametrize("method", FOUR)
@pytest.mark.parametrize("case, message", [
    ("three collinear", "collinear"),
    ("line 1e-9", r"collinear: condition number [\d.e+]+ > 1e\+06"),
    ("one place", "all at one location"),
])
def test_degenerate_sets_raise(method, case, message):
    rng = np.random.default_rng(3)
    if case == "three collinear":
        a = np.outer([0.0, 0.02, 0.05], [0.6, 0.8, 0.0]) + 0.1
    elif case == "line 1e-9":
        a = np.outer(np.linspace(0, 0.1, 10), [0.0, 0.6, 0.8]) + rng.normal(0, 1e-10, (10, 3))
    else:
        a = np.full((5, 3), 0.2)
    with pytest.raises(RegistrationError, match=f"^{method}: .*{message}"):
        register_points(a, g.transform_points(random_transform(rng), a), method)


def test_orthonormal_refuses_an_elongated_set_that_svd_resolves():
    """MᵀM squares M's condition number: a line 0.1 mm thick over 100 mm (points condition
    ~3e3) is resolved by the SVD to ~1e-12 rad, but not by MᵀM's eigenvectors; refused."""
    rng = np.random.default_rng(8)
    a = np.outer(np.linspace(-0.05, 0.05, 10), [0.6, 0.8, 0.0]) + rng.normal(0, 1e-4, (10, 3)) * [0.8, -0.6, 1.0]
    T = random_transform(rng)
    b = g.transform_points(T, a)
    assert rotation_gap(register_rigid(a, b).matrix, T) < 1e-10
    with pytest.raises(RegistrationError, match=r"orthonormal: MᵀM has condition number .* \(more than 1e-08 rad\); "
                                                r"the SVD method \('rigid'\) resolves this set"):
        register_rigid_orthonormal(a, b)


def test_dual_quaternion_refuses_points_far_from_the_origin():
    """Uncentred moments: 1 mm of spread 100 m from the origin is not resolved by A's eigengap."""
    rng = np.random.default_rng(9)
    a = rng.uniform(-5e-4, 5e-4, (10, 3)) + 100.0
    T = random_transform(rng)
    b = g.transform_points(T, a)
    assert rotation_gap(register_rigid(a, b).matrix, T) < 1e-9
    with pytest.raises(RegistrationError, match=r"dual-quaternion: A's eigengap .* \(more than 1e-08 rad\)"):
        register_rigid_dual_quaternion(a, b)


def test_weights_scale_free_and_zero_weight_drops_a_point():
    rng = np.random.default_rng(4)
    a = cloud(rng, 12)
    b = g.transform_points(random_transform(rng), a) + rng.normal(0, 1e-3, (12, 3))
    b[5] += 0.03
    w = rng.uniform(0.5, 2.0, 12)
    w0 = w.copy()
    w0[5] = 0.0
    keep = np.arange(12) != 5
    for m in ("orthonormal", "dual-quaternion"):
        assert np.abs(register_points(a, b, m, 7.5 * w).matrix - register_points(a, b, m, w).matrix).max() < 1e-12
        assert np.abs(register_points(a, b, m, w0).matrix - register_points(a[keep], b[keep], m, w[keep]).matrix
                      ).max() < 1e-12
        assert rotation_gap(register_points(a, b, m, w0).matrix, register_points(a, b, m, w).matrix) > 1e-6


@pytest.mark.parametrize("method", ["orthonormal", "dual-quaternion"])
def test_cli_register_points_takes_the_new_methods(method, tmp_path, capsys):
    out = tmp_path / "T.yaml"
    cli_main(["register", "points", str(SAMPLE), "--method", method, "-o", str(out)])
    assert f"{method}: 408 points" in capsys.readouterr().out
    rec = read_transform_yaml(out)
    assert rec.method == method and rec.transform_type == "rigid"
    pairs = read_point_pairs(SAMPLE)
    assert rotation_gap(rec.matrix, register_rigid(pairs.src, pairs.dst).matrix) < 1e-9
