"""How far a point registration can be trusted: FRE, expected FRE and TRE, and a Monte Carlo
simulation that checks both predictions.

FLE (fiducial localisation error) is the RMS 3-D error of one point, isotropic, in metres.
When both point sets are noisy use ⟨FLE²⟩ = ⟨FLE²_src⟩ + ⟨FLE²_dst⟩.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import RegistrationError
from .points import METHODS, register_points


def fiducial_registration_error(T, src, dst):
    """Distances ‖dst − T(src)‖ per point (N,) and their RMS, metres. T may be affine."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(dst - geometry.transform_points(T, src), axis=1)
    return d, float(np.sqrt(np.mean(d ** 2)))


def expected_fre(fle_rms, n_points, method="rigid"):
    """Expected RMS FRE: √⟨FRE²⟩ = √(1 − p / 3N) · FLE, p = 6 rigid, 7 similarity, 12 affine.

    Exact for the linear affine fit; first order for rigid and similarity.
    Reference: Fitzpatrick, West, Maurer, IEEE TMI 17(5), 1998 (p = 6); Sibson 1978 in general.
    """
    p = METHODS[method][1] if method in METHODS else None
    if p is None:
        raise RegistrationError(f"unknown method {method!r}")
    if 3 * n_points <= p:
        raise RegistrationError(f"{method}: {n_points} points leave no residual degrees of freedom (need 3N > {p})")
    return float(np.sqrt(1.0 - p / (3.0 * n_points)) * fle_rms)


def expected_tre(fiducials, targets, fle_rms):
    """Expected RMS target registration error of a rigid registration at target point(s).

    ⟨TRE²(r)⟩ ≈ ⟨FLE²⟩/N · (1 + ⅓ Σₖ dₖ²/fₖ²), where, along the principal axes k of the
    fiducial configuration, dₖ is the distance of r from axis k and fₖ the RMS distance of the
    fiducials from it. fiducials (N, 3) and targets (..., 3) in the same frame (metres).
    Returns (...,) metres. Reference: Fitzpatrick, West, Maurer, "Predicting error in rigid-body
    point-based registration", IEEE TMI 17(5), 1998, eq. 46.
    """
    X = np.asarray(fiducials, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 3:
        raise RegistrationError(f"expected_tre: fiducials must be (N >= 3, 3), got {X.shape}")
    c = X.mean(axis=0)
    Xc = X - c
    lam, V = np.linalg.eigh(Xc.T @ Xc)
    n = len(X)
    f2 = (lam.sum() - lam) / n                       # mean squared distance from each axis
    if np.any(f2 <= 0):
        raise RegistrationError("expected_tre: fiducials are collinear")
    r = np.asarray(targets, dtype=np.float64) - c
    along = r @ V                                     # coordinates on the principal axes
    d2 = np.sum(r ** 2, axis=-1)[..., None] - along ** 2
    return np.sqrt(fle_rms ** 2 / n * (1.0 + np.sum(d2 / f2, axis=-1) / 3.0))


@dataclass
class MonteCarloErrors:
    """Simulated and predicted RMS errors (metres) of ``n_trials`` noisy registrations."""

    fre_rms: float
    fre_predicted: float
    tre_rms: np.ndarray
    tre_predicted: np.ndarray
    n_trials: int


def simulate_registration_error(fiducials, targets, fle_rms, method="rigid", n_trials=2000, seed=0, T_true=None):
    """Monte Carlo of FRE and TRE: register ``fiducials`` to T_true(fiducials) + isotropic
    Gaussian noise of RMS ``fle_rms`` (σ = FLE/√3 per axis), ``n_trials`` times.

    Returns :class:`MonteCarloErrors` with the RMS over trials of FRE and of the error at each
    target, beside :func:`expected_fre` and (for rigid methods) :func:`expected_tre`.
    """
    X = np.asarray(fiducials, dtype=np.float64)
    r = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    T = np.eye(4) if T_true is None else np.asarray(T_true, dtype=np.float64)
    rng = np.random.default_rng(seed)
    Y = geometry.transform_points(T, X)
    r_true = geometry.transform_points(T, r)
    fre2 = np.empty(n_trials)
    tre2 = np.empty((n_trials, len(r)))
    sigma = fle_rms / np.sqrt(3.0)
    for k in range(n_trials):
        res = register_points(X, Y + rng.normal(0.0, sigma, Y.shape), method)
        fre2[k] = res.fre_rms ** 2
        tre2[k] = np.sum((res.apply(r) - r_true) ** 2, axis=1)
    rigid = METHODS[method][1] == 6
    return MonteCarloErrors(
        fre_rms=float(np.sqrt(fre2.mean())), fre_predicted=expected_fre(fle_rms, len(X), method),
        tre_rms=np.sqrt(tre2.mean(axis=0)),
        tre_predicted=expected_tre(X, r, fle_rms) if rigid else np.full(len(r), np.nan), n_trials=n_trials)
