"""Per-group evaluation of a point registration, as a user of a haptic–tracker rig runs it:
each group (e.g. six stylus points taken at one place) gets one error figure."""

from dataclasses import dataclass

import numpy as np

from ..errors import RegistrationError
from ..report import describe
from .error_analysis import fiducial_registration_error
from .points import register_points

#: metric name → (function of per-point distances in mm, unit, description)
METRICS = {
    "rmse": (lambda d: float(np.sqrt(np.mean(d ** 2))), "mm", "RMS distance"),
    "mean": (lambda d: float(np.mean(d)), "mm", "mean distance"),
    "mse": (lambda d: float(np.mean(d ** 2)), "mm²", "mean squared distance"),
}


@dataclass
class GroupEvaluation:
    """Per-group errors of one registration method.

    groups: labels in order of appearance; errors: one figure per group in ``unit``;
    stats: :func:`pipelines.report.describe` of the errors; matrix: the transform fitted on
    all points; cv: whether each group's error comes from a fit that left that group out.
    """

    method: str
    metric: str
    unit: str
    cv: bool
    groups: list
    n_points: np.ndarray
    errors: np.ndarray
    stats: dict
    matrix: np.ndarray


def evaluate_groups(pairs, method="affine", metric="rmse", cv=False, min_group_points=3):
    """Error per group of paired points (:class:`pipelines.io.PointPairs` with groups).

    Fit on all points (``cv=False``), or, for each group, fit on all other groups and measure
    the held-out group (leave-one-group-out cross-validation, ``cv=True``: the honest figure
    for new points). Distances are converted to millimetres for the metric. A group with fewer
    than ``min_group_points`` points raises RegistrationError: its figure would be noise.
    """
    if metric not in METRICS:
        raise RegistrationError(f"unknown metric {metric!r}; expected one of {', '.join(METRICS)}")
    if pairs.group is None:
        raise RegistrationError("per-group evaluation needs a 'group' column in the points CSV")
    labels, first, inverse = np.unique(pairs.group, return_index=True, return_inverse=True)
    order = np.argsort(first)
    sizes = np.bincount(inverse, minlength=len(labels))
    small = [f"'{labels[g]}' ({sizes[g]})" for g in order if sizes[g] < min_group_points]
    if small:
        raise RegistrationError(f"group(s) with fewer than {min_group_points} points: {', '.join(small[:10])}")
    fn, unit, _ = METRICS[metric]
    if cv and len(labels) < 2:
        raise RegistrationError("leave-one-group-out needs at least 2 groups")
    full = register_points(pairs.src, pairs.dst, method)
    errors, counts = [], []
    for g in order:
        inside = inverse == g
        if cv:
            try:
                T = register_points(pairs.src[~inside], pairs.dst[~inside], method).matrix
            except RegistrationError as e:
                raise RegistrationError(f"group '{labels[g]}' left out: {e}") from None
        else:
            T = full.matrix
        d, _ = fiducial_registration_error(T, pairs.src[inside], pairs.dst[inside])
        errors.append(fn(d * 1e3))
        counts.append(int(inside.sum()))
    errors = np.array(errors)
    return GroupEvaluation(method=method, metric=metric, unit=unit, cv=cv, groups=[str(labels[g]) for g in order],
                           n_points=np.array(counts), errors=errors, stats=describe(errors), matrix=full.matrix)
