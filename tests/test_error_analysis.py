import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.errors import RegistrationError
from pipelines.registration import (expected_fre, expected_tre, fiducial_registration_error, register_rigid,
                                    simulate_registration_error)

from conftest import random_transform

FLE = 0.3e-3     # 0.3 mm RMS, isotropic


def fiducials(n, seed):
    rng = np.random.default_rng(seed)
    # an anisotropic marker layout, ~100 × 60 × 30 mm
    return rng.normal(0, 1, (n, 3)) * [0.05, 0.03, 0.015]


@pytest.mark.parametrize("n", [6, 10, 30])
def test_monte_carlo_fre_and_tre_match_fitzpatrick(n):
    X = fiducials(n, seed=n)
    targets = np.array([[0, 0, 0], [0.1, 0.05, -0.08], [0.25, -0.1, 0.3]])
    T = random_transform(np.random.default_rng(7))
    mc = simulate_registration_error(X, targets, FLE, "rigid", n_trials=3000, seed=n, T_true=T)
    assert abs(mc.fre_rms / mc.fre_predicted - 1) < 0.05
    assert np.all(np.abs(mc.tre_rms / mc.tre_predicted - 1) < 0.05), (mc.tre_rms, mc.tre_predicted)
    assert np.isclose(mc.fre_predicted, np.sqrt(1 - 2 / n) * FLE)


@pytest.mark.parametrize("method, p", [("affine", 12), ("similarity", 7)])
def test_monte_carlo_fre_other_models(method, p):
    X = fiducials(10, seed=1)
    mc = simulate_registration_error(X, [[0, 0, 0]], FLE, method, n_trials=3000, seed=2)
    assert abs(mc.fre_rms / mc.fre_predicted - 1) < 0.05
    assert np.isclose(mc.fre_predicted, np.sqrt(1 - p / 30) * FLE)


def test_tre_formula_properties():
    X = fiducials(8, seed=4)
    c = X.mean(0)
    # at the centroid TRE² = FLE²/N; it grows with distance from the centroid
    assert np.isclose(expected_tre(X, c, FLE), FLE / np.sqrt(8))
    far = expected_tre(X, [c + [0, 0, 0.1 * k] for k in range(4)], FLE)
    assert np.all(np.diff(far) > 0)
    # it does not depend on how the configuration is placed in space
    T = random_transform(np.random.default_rng(0))
    r = np.array([0.1, 0.2, -0.1])
    assert np.isclose(expected_tre(g.transform_points(T, X), g.transform_points(T, r), FLE), expected_tre(X, r, FLE))
    with pytest.raises(RegistrationError, match="collinear"):
        expected_tre(np.outer(np.arange(5.0), [1, 1, 0]), r, FLE)


def test_expected_fre_needs_residual_dof():
    with pytest.raises(RegistrationError, match="no residual degrees of freedom"):
        expected_fre(FLE, 4, "affine")


def test_fre_of_a_given_transform():
    rng = np.random.default_rng(5)
    a = fiducials(9, 5)
    b = a + rng.normal(0, 1e-3, a.shape)
    res = register_rigid(a, b)
    d, rms = fiducial_registration_error(res.matrix, a, b)
    assert np.allclose(d, res.distances) and np.isclose(rms, res.fre_rms)
