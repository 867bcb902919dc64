import json

import numpy as np
import pytest
import yaml
from hypothesis import given, strategies as st

from pipelines import geometry as g
from pipelines.calibration.chain import ChainLink, analyze_chain, chain_jacobians
from pipelines.calibration.chain_files import chain_markdown, load_chain, write_chain_report
from pipelines.calibration.pivot import pivot_calibration
from pipelines.errors import CalibrationError, FileFormatError
from pipelines.io import ChainFile, TransformRecord, read_chain_yaml, read_transform_yaml, write_chain_yaml, write_transform_yaml

from conftest import random_transform


def random_cov(rng, sigma_t=1e-3, sigma_r=2e-3):
    """A random full-rank 6×6 covariance with roughly the given σ (m, rad)."""
    B = rng.normal(size=(6, 6)) * np.r_[[sigma_t] * 3, [sigma_r] * 3][:, None] / np.sqrt(6)
    return B @ B.T


def random_chain(rng, n, scale=0.5, **kw):
    return [ChainLink(random_transform(rng, scale), random_cov(rng, **kw), name=f"L{k + 1}",
                      inverse=bool(rng.integers(2))) for k in range(n)]


def numeric_jacobians(links, h=1e-6):
    """Central differences of the composed pose delta w.r.t. each stored link's perturbation."""
    def compose(k, d):
        Ts = [g.perturb(l.matrix, d) if i == k else l.matrix for i, l in enumerate(links)]
        return g.compose(*[g.invert_transform(T) if l.inverse else T for T, l in zip(Ts, links)])

    C = compose(-1, None)
    J = np.zeros((len(links), 6, 6))
    for k in range(len(links)):
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            J[k, :, j] = (g.pose_delta(compose(k, e), C) - g.pose_delta(compose(k, -e), C)) / (2 * h)
    return J


# --------------------------------------------------------------------------- first order
@given(st.integers(0, 10_000), st.integers(1, 5))
def test_analytic_jacobians_match_central_differences(seed, n):
    links = random_chain(np.random.default_rng(seed), n, scale=1.0)
    C, J = chain_jacobians(links)
    assert np.allclose(C, g.compose(*[l.effective for l in links]))
    assert np.abs(J - numeric_jacobians(links)).max() < 1e-7


@given(st.integers(0, 10_000), st.integers(1, 6))
def test_shares_sum_to_one(seed, n):
    rng = np.random.default_rng(seed)
    a = analyze_chain(random_chain(rng, n), target=rng.uniform(-0.3, 0.3, 3), n_samples=0)
    assert np.isclose(a.share_translation.sum(), 1.0) and np.isclose(a.share_rotation.sum(), 1.0)
    assert np.all(a.share_translation >= 0) and np.all(a.share_rotation >= 0)
    assert np.allclose(sum(c.target_covariance for c in a.contributions), a.target_covariance)
    assert a.monte_carlo is None


@pytest.mark.parametrize("seed", [0, 1])
def test_monte_carlo_agrees_with_first_order(seed):
    rng = np.random.default_rng(seed)
    links = random_chain(rng, 4, scale=1.0, sigma_t=1e-3, sigma_r=2e-3)
    a = analyze_chain(links, target=[0.02, -0.01, 0.25], n_samples=20000, seed=seed)
    mc = a.monte_carlo
    assert abs(mc.target_trace_ratio - 1) < 0.10 and abs(mc.rotation_trace_ratio - 1) < 0.10
    # the whole matrices, not only their traces
    assert np.abs(mc.target_covariance - a.target_covariance).max() < 0.1 * np.abs(a.target_covariance).max()
    assert np.abs(mc.pose_covariance - a.covariance).max() < 0.1 * np.abs(a.covariance).max()


def test_one_link_reproduces_its_covariance(rng):
    link = ChainLink(random_transform(rng), random_cov(rng), name="only")
    a = analyze_chain([link], n_samples=0)
    assert np.allclose(a.matrix, link.matrix)
    assert np.allclose(a.covariance, link.covariance, rtol=1e-12, atol=0)
    assert np.allclose(a.target_covariance, link.covariance[:3, :3], rtol=1e-12, atol=0)
    assert a.share_translation.tolist() == [1.0] and a.share_rotation.tolist() == [1.0]


def test_inverse_flag_composes_to_identity_with_the_right_covariance(rng):
    A = random_transform(rng, 1.0)
    cov = random_cov(rng)
    links = [ChainLink(A, cov, name="A"), ChainLink(A, cov, name="A_inv", inverse=True)]
    a = analyze_chain(links, target=[0.0, 0.0, 0.1], n_samples=20000, seed=3)
    assert np.allclose(a.matrix, np.eye(4), atol=1e-12)
    # theory: the two independent perturbations both reach the identity as ±P(t_A) δ, P = [[I, [t]×], [0, I]]
    P = np.eye(6)
    P[:3, 3:] = g.skew(A[:3, 3])
    assert np.allclose(a.covariance, 2 * P @ cov @ P.T, rtol=1e-10, atol=1e-18)
    assert np.allclose(a.share_translation, 0.5) and np.allclose(a.share_rotation, 0.5)
    mc = a.monte_carlo
    assert abs(mc.target_trace_ratio - 1) < 0.10 and abs(mc.rotation_trace_ratio - 1) < 0.10
    assert np.abs(mc.pose_covariance - a.covariance).max() < 0.1 * np.abs(a.covariance).max()


def test_single_inverted_link_matches_monte_carlo(rng):
    link = ChainLink(random_transform(rng, 1.0), random_cov(rng), name="inv", inverse=True)
    a = analyze_chain([link], target=[0.1, 0.0, 0.0], n_samples=20000, seed=1)
    assert np.allclose(a.matrix, g.invert_transform(link.matrix))
    assert not np.allclose(a.covariance, link.covariance, rtol=0.1)          # inversion does move it
    assert np.abs(a.monte_carlo.pose_covariance - a.covariance).max() < 0.1 * np.abs(a.covariance).max()


def test_zero_covariance_link_has_zero_share(rng):
    links = random_chain(rng, 3)
    links[1] = ChainLink(links[1].matrix, np.zeros((6, 6)), name="exact")
    a = analyze_chain(links, target=[0.05, 0.0, 0.2], n_samples=2000)
    assert a.share_translation[1] == 0.0 and a.share_rotation[1] == 0.0
    assert not a.contributions[1].target_std_m.any()
    assert np.isclose(a.share_translation.sum(), 1.0)
    exact = analyze_chain([ChainLink(np.eye(4), np.zeros((6, 6)))], n_samples=100)
    assert exact.share_translation.tolist() == [0.0] and not exact.covariance.any()
    assert np.isnan(exact.monte_carlo.target_trace_ratio)


def test_pivot_tip_as_last_link(rng):
    """The tip record of a pivot calibration feeds a chain: its rotation block is zero."""
    axes = rng.normal(size=(30, 3))
    R = g.so3_exp(axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(rng.uniform(10, 30, (30, 1))))
    tip, pivot = np.array([0.0, 0.01, 0.15]), np.array([0.1, 0.0, 1.2])
    T = g.make_transform(R, pivot - R @ tip + rng.normal(0, 3e-4, (30, 3)))
    rec = pivot_calibration(T).to_record("pointer")
    links = [ChainLink.from_sigmas(T[0], 2e-4, 1e-3, name="tracker_pointer"),
             ChainLink.from_record(rec, name="pointer_tip")]
    a = analyze_chain(links, n_samples=20000)
    assert np.allclose(a.target_first_m, g.transform_points(T[0], rec.matrix[:3, 3]))
    assert a.contributions[1].share_rotation == 0.0 and a.contributions[1].share_translation > 0
    assert abs(a.monte_carlo.target_trace_ratio - 1) < 0.10


def test_bad_links_are_rejected(rng):
    with pytest.raises(CalibrationError, match="at least one link"):
        analyze_chain([])
    with pytest.raises(CalibrationError, match="not positive semi-definite"):
        ChainLink(np.eye(4), -np.eye(6), name="neg")
    with pytest.raises(CalibrationError, match=r"covariance: expected shape \(6, 6\)"):
        ChainLink(np.eye(4), np.eye(3), name="small")
    with pytest.raises(CalibrationError, match="sigmas must be finite and >= 0"):
        ChainLink.from_sigmas(np.eye(4), [-1, 0, 0], 0.0)
    with pytest.raises(CalibrationError, match="target must be 3 finite numbers"):
        analyze_chain([ChainLink(np.eye(4), np.eye(6))], target=[0, 0])
    with pytest.raises(CalibrationError, match="no covariance"):
        ChainLink.from_record(TransformRecord(np.eye(4)), name="bare")


def test_frame_names_are_checked():
    good = [ChainLink(np.eye(4), np.eye(6) * 1e-8, parent="tracker", child="marker"),
            ChainLink(np.eye(4), np.eye(6) * 1e-8, parent="tip", child="marker", inverse=True)]
    a = analyze_chain(good, n_samples=0)
    assert a.frame_warnings == [] and (a.first_frame, a.last_frame) == ("tracker", "tip")
    bad = [good[0], ChainLink(np.eye(4), np.eye(6) * 1e-8, parent="camera", child="x")]
    assert "ends in frame 'marker' but link 2" in analyze_chain(bad, n_samples=0).frame_warnings[0]


# --------------------------------------------------------------------------- chain YAML
def write_chain_files(tmp_path, rng):
    A, B = random_transform(rng), random_transform(rng)
    covA = random_cov(rng)
    write_transform_yaml(tmp_path / "tf" / "camera_tracker.yaml",
                         TransformRecord(A, parent="camera", child="tracker", covariance=covA))
    write_transform_yaml(tmp_path / "tf" / "bare.yaml", TransformRecord(B, parent="camera", child="marker"))
    H = np.eye(4)
    H[:3, 3] = [10.0, 0.0, 120.0]                        # mm
    doc = {
        "units": "mm",
        "target_point_mm": [1.0, 2.0, 3.0],
        "links": [
            {"file": "tf/camera_tracker.yaml", "inverse": True},
            {"file": "tf/bare.yaml", "name": "marker", "sigma_translation_m": 1e-4, "sigma_rotation_rad": [1e-3, 0, 0]},
            {"name": "hand_eye", "matrix": H.tolist(), "parent": "marker", "child": "drill",
             "sigma_translation_mm": [0.5, 0.5, 0.2], "sigma_rotation_deg": 0.1},
        ],
    }
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump(doc))
    return A, B, covA


def test_load_chain(tmp_path, rng):
    A, B, covA = write_chain_files(tmp_path, rng)
    chain = load_chain(tmp_path / "chain.yaml")
    l1, l2, l3 = chain.links
    assert (l1.name, l1.inverse, l1.frames) == ("camera_tracker", True, ("tracker", "camera"))
    assert np.allclose(l1.matrix, A) and np.allclose(l1.covariance, covA, rtol=1e-12, atol=0)
    assert np.allclose(l2.matrix, B) and np.allclose(np.diag(l2.covariance), [1e-8] * 3 + [1e-6, 0, 0])
    assert np.allclose(l3.matrix[:3, 3], [0.010, 0.0, 0.120])
    assert np.allclose(l3.sigma_translation_m, [5e-4, 5e-4, 2e-4]) and np.allclose(l3.sigma_rotation_rad, np.radians(0.1))
    assert np.allclose(chain.target_m, [1e-3, 2e-3, 3e-3])
    a = analyze_chain(chain.links, target=chain.target_m, n_samples=0)
    assert np.allclose(a.matrix, g.invert_transform(A) @ B @ l3.matrix)
    assert a.frame_warnings == [] and (a.first_frame, a.last_frame) == ("tracker", "drill")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("units"), "missing key 'units'"),
    (lambda d: d.update(units="inch"), "units: expected one of"),
    (lambda d: d.update(target="x"), "target: unknown key"),
    (lambda d: d.update(links=[]), "links: expected a non-empty list"),
    (lambda d: d["links"][2].pop("sigma_rotation_deg"), "links[2].sigma_translation_mm: given without sigma_rotation"),
    (lambda d: d["links"][2].update(sigma_translation=[1, 1, 1]), "links[2].sigma_translation: unknown key"),
    (lambda d: d["links"][2].update(sigma_rotation_deg=[1, 1]), "links[2].sigma_rotation_deg: expected shape (3,)"),
    (lambda d: d["links"][2].update(sigma_rotation_deg=[1, -1, 1]), "links[2].sigma_rotation_deg: sigmas must be >= 0"),
    (lambda d: [d["links"][2].pop(k) for k in ("sigma_translation_mm", "sigma_rotation_deg")],
     "links[2]: an inline matrix needs sigma"),
    (lambda d: d["links"][2].update(matrix=[[1, 0, 0], [0, 1, 0]]), "links[2].matrix: expected shape (4, 4)"),
    (lambda d: d["links"][2].update(matrix=[[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "links[2].matrix: not a rigid transform: rotation: not orthonormal"),
    (lambda d: d["links"][0].update(inverse="yes"), "links[0].inverse: expected true or false"),
    (lambda d: d["links"][0].update(matrix=np.eye(4).tolist()), "links[0]: give exactly one of 'file' and 'matrix'"),
    (lambda d: d["links"][0].update(file="tf/missing.yaml"), "links[0].file: "),
    (lambda d: d["links"][1].pop("sigma_translation_m"), "links[1].sigma_rotation_rad: given without"),
    (lambda d: [d["links"][1].pop(k) for k in ("sigma_translation_m", "sigma_rotation_rad")],
     "bare.yaml has no covariance"),
    (lambda d: d["links"][1].update(file="tf/broken.yaml"), "links[1].file: "),
    (lambda d: d.update(target_point_m=[0, 0, 0]), "give one of target_point_m, target_point_mm"),
])
def test_load_chain_errors_name_the_file_and_the_key(tmp_path, rng, edit, message):
    write_chain_files(tmp_path, rng)
    (tmp_path / "tf" / "broken.yaml").write_text("parent: a\nchild: b\nmatrix: [[1, 0], [0, 1]]\n")
    doc = yaml.safe_load((tmp_path / "chain.yaml").read_text())
    edit(doc)
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(FileFormatError) as e:
        load_chain(tmp_path / "chain.yaml")
    text = str(e.value)
    assert text.startswith(str(tmp_path / "chain.yaml")) and message in text
    if "file: " in message:
        assert ("no such file 'tf/missing.yaml'" in text) or ("broken.yaml:3: matrix: expected shape (4, 4)" in text)


def test_load_chain_rejects_bad_yaml(tmp_path):
    (tmp_path / "c.yaml").write_text("units: m\nlinks: [\n")
    with pytest.raises(FileFormatError, match="not valid YAML"):
        load_chain(tmp_path / "c.yaml")
    with pytest.raises(FileFormatError, match="c2.yaml"):
        load_chain(tmp_path / "c2.yaml")


def test_chain_yaml_round_trip(tmp_path, rng):
    """write_chain_yaml writes every link inline; reading it back gives the same chain."""
    write_chain_files(tmp_path, rng)
    first = read_chain_yaml(tmp_path / "chain.yaml")
    write_chain_yaml(tmp_path / "again.yaml", ChainFile(links=first.links, target_m=first.target_m,
                                                         description="round trip"))
    again = read_chain_yaml(tmp_path / "again.yaml")
    assert again.description == "round trip" and np.allclose(again.target_m, first.target_m, rtol=0, atol=1e-15)
    for a, b in zip(first.links, again.links):
        assert (a.name, a.inverse, a.parent, a.child) == (b.name, b.inverse, b.parent, b.child)
        assert b.source == "inline"
        assert np.allclose(a.matrix, b.matrix, rtol=0, atol=1e-15)
        assert np.allclose(a.covariance, b.covariance, rtol=1e-12, atol=0)


@pytest.mark.parametrize("cov, message", [
    (-np.eye(6), "not positive semi-definite"),
    (np.triu(np.ones((6, 6))), "not symmetric"),
    (np.eye(5), "expected shape (6, 6)"),
])
def test_inline_covariance_is_checked(tmp_path, cov, message):
    doc = {"units": "m", "links": [{"matrix": np.eye(4).tolist(), "covariance": cov.tolist()}]}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(FileFormatError) as e:
        read_chain_yaml(tmp_path / "c.yaml")
    assert str(e.value).startswith(str(tmp_path / "c.yaml") + ":") and message in str(e.value)
    doc["links"][0].update(covariance=np.eye(6).tolist(), sigma_translation_m=0.0, sigma_rotation_rad=0.0)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(FileFormatError, match="give sigma keys or covariance, not both"):
        read_chain_yaml(tmp_path / "c.yaml")


# --------------------------------------------------------------------------- report
def test_write_chain_report(tmp_path, rng):
    write_chain_files(tmp_path, rng)
    chain = load_chain(tmp_path / "chain.yaml")
    a = analyze_chain(chain.links, target=chain.target_m, n_samples=5000)
    paths = write_chain_report(a, tmp_path / "out")
    md = paths["markdown"].read_text()
    assert md == chain_markdown(a)
    for c in a.contributions:
        assert f"| {c.name} |" in md and f"{c.share_translation:.4f}" in md
    assert "Monte-Carlo check (5000 samples, seed 0)" in md and "`tracker` → `drill`" in md
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(paths["json"].read_text())
    assert np.isclose(sum(l["share_translation"] for l in doc["links"]), 1.0)
    assert np.allclose(doc["target_covariance_m2"], a.target_covariance)
    rec = read_transform_yaml(paths["yaml"])
    assert (rec.parent, rec.child, rec.method, rec.n_samples) == ("tracker", "drill", "chain", 3)
    assert np.allclose(rec.matrix, a.matrix, atol=1e-15)
    assert np.allclose(rec.covariance, a.covariance, rtol=1e-12, atol=0)
    assert np.allclose(rec.extra["share_rotation"], a.share_rotation)
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_report_of_an_exact_chain_writes_valid_json(tmp_path):
    a = analyze_chain([ChainLink(np.eye(4), np.zeros((6, 6)), name="exact")], n_samples=10)
    paths = write_chain_report(a, tmp_path)
    doc = json.loads(paths["json"].read_text())
    assert doc["monte_carlo"]["target_trace_ratio"] is None
    assert read_transform_yaml(paths["yaml"]).residuals["monte_carlo_target_trace_ratio"] is None
