"""Registration: paired point sets (affine; rigid by SVD, unit quaternions, orthonormal matrices and
dual quaternions; similarity), their error analysis, and per-group evaluation."""

from .error_analysis import (MonteCarloErrors, expected_fre, expected_tre, fiducial_registration_error,
                             simulate_registration_error)
from .evaluate import METRICS, GroupEvaluation, evaluate_groups
from .points import (METHODS, AffineDecomposition, RegistrationResult, decompose_affine, register_affine,
                     register_points, register_rigid, register_rigid_dual_quaternion, register_rigid_horn,
                     register_rigid_orthonormal, register_similarity)

__all__ = [
    "AffineDecomposition", "GroupEvaluation", "METHODS", "METRICS", "MonteCarloErrors", "RegistrationResult",
    "decompose_affine", "evaluate_groups", "expected_fre", "expected_tre", "fiducial_registration_error",
    "register_affine", "register_points", "register_rigid", "register_rigid_dual_quaternion", "register_rigid_horn",
    "register_rigid_orthonormal", "register_similarity", "simulate_registration_error",
]
