import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.errors import RegistrationError
from pipelines.io import PointPairs
from pipelines.registration import evaluate_groups
from pipelines.report import describe, stats_markdown


@pytest.fixture
def pairs():
    rng = np.random.default_rng(11)
    centres = rng.uniform(-0.08, 0.08, (12, 3))
    src = (centres[:, None] + rng.uniform(-0.015, 0.015, (12, 5, 3))).reshape(-1, 3)
    M = g.so3_exp([0.1, 0.5, -0.3]) @ np.diag([1.01, 0.99, 1.0])
    dst = src @ M.T + [0.3, 0.1, 1.2] + rng.normal(0, 1e-4, src.shape)
    return PointPairs(src, dst, np.repeat([f"p{i}" for i in range(12)], 5))


def normal_equation_affine(a, b):
    at, bt = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    return bt.T @ at @ np.linalg.inv(at.T @ at)


def test_stats_equal_independent_numpy(pairs):
    ev = evaluate_groups(pairs, "affine", "rmse")
    T = normal_equation_affine(pairs.src, pairs.dst)
    ref = []
    for gname in dict.fromkeys(pairs.group):
        m = pairs.group == gname
        r = pairs.dst[m] - (pairs.src[m] @ T[:3, :3].T + T[:3, 3])
        ref.append(np.sqrt(np.mean(np.sum(r ** 2, axis=1))) * 1e3)
    ref = np.array(ref)
    assert np.allclose(ev.errors, ref, rtol=1e-9)
    s = ev.stats
    assert s["n"] == 12
    assert np.isclose(s["mean"], ref.mean()) and np.isclose(s["median"], np.median(ref))
    assert np.isclose(s["std"], ref.std(ddof=1)) and np.isclose(s["variance"], ref.var(ddof=1))
    assert np.isclose(s["min"], ref.min()) and np.isclose(s["max"], ref.max())
    assert np.isclose(s["range"], np.ptp(ref))
    assert np.isclose(s["q1"], np.quantile(ref, 0.25)) and np.isclose(s["q3"], np.quantile(ref, 0.75))
    assert np.isclose(s["iqr"], np.quantile(ref, 0.75) - np.quantile(ref, 0.25))


def test_cross_validation_holds_each_group_out(pairs):
    cv = evaluate_groups(pairs, "affine", "mean", cv=True)
    fit = evaluate_groups(pairs, "affine", "mean", cv=False)
    keep = pairs.group != "p4"
    T = normal_equation_affine(pairs.src[keep], pairs.dst[keep])
    m = ~keep
    d = np.linalg.norm(pairs.dst[m] - (pairs.src[m] @ T[:3, :3].T + T[:3, 3]), axis=1)
    assert np.isclose(cv.errors[4], d.mean() * 1e3)
    assert cv.stats["mean"] > fit.stats["mean"]          # held-out groups fit worse on average


def test_metrics_are_consistent(pairs):
    rmse = evaluate_groups(pairs, "rigid", "rmse").errors
    mse = evaluate_groups(pairs, "rigid", "mse").errors
    mean = evaluate_groups(pairs, "rigid", "mean").errors
    assert np.allclose(mse, rmse ** 2) and np.all(mean <= rmse + 1e-12)


def test_evaluation_errors(pairs):
    with pytest.raises(RegistrationError, match="needs a 'group' column"):
        evaluate_groups(PointPairs(pairs.src, pairs.dst), "affine")
    small = PointPairs(pairs.src[:12], pairs.dst[:12], np.array(["a"] * 5 + ["b"] * 5 + ["c"] * 2))
    with pytest.raises(RegistrationError, match=r"fewer than 3 points: 'c' \(2\)"):
        evaluate_groups(small, "affine")
    with pytest.raises(RegistrationError, match="unknown metric"):
        evaluate_groups(pairs, "affine", "median")
    # leaving a group out can leave too few points for the fit: say which group
    two = PointPairs(pairs.src[:8], pairs.dst[:8], np.array(["a"] * 3 + ["b"] * 5))
    with pytest.raises(RegistrationError, match="group 'b' left out: affine: needs at least 4 points"):
        evaluate_groups(two, "affine", cv=True)


def test_describe_and_table():
    s = describe([1.0, 2.0, 4.0, 8.0])
    assert s["range"] == 7.0 and s["n"] == 4 and np.isclose(s["q3"] - s["q1"], s["iqr"])
    table = stats_markdown({"fit_all": s}, "mm")
    assert "| variance (mm²) |" in table and "| median | 3.000000 |" in table
    assert describe([2.5])["std"] == 0.0
