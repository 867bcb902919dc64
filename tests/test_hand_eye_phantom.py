"""The point-cloud route to the microscope's X (pipelines.calibration.hand_eye_phantom):
X = T_tracker_rig⁻¹ · T_tracker_phantom · T_cam_phantom⁻¹ with its first-order covariance,
static-marker averaging, the comparison with a hand-eye X, and the CLI on the sample session."""

import numpy as np
import pytest
import yaml

from pipelines import geometry
from pipelines.calibration.hand_eye_phantom import (STATIC_MAX_TRANSLATION_M, compare_hand_eye, hand_eye_from_phantom,
                                                    static_pose)
from pipelines.cli import main
from pipelines.errors import CalibrationError
from pipelines.io import TransformRecord, read_camera_yaml, read_transform_yaml, write_transform_yaml, write_tum
from pipelines.samples import rig_session

from conftest import random_transform

RNG = np.random.default_rng(21)
T_RIG = random_transform(RNG, 1.0)
X_TRUE = random_transform(RNG, 0.2)
T_PH = random_transform(RNG, 1.0)
T_CAM_PH = geometry.compose(geometry.invert_transform(X_TRUE), geometry.invert_transform(T_RIG), T_PH)


def cov(sigma_t, sigma_r, seed):
    """A full (correlated) 6×6 covariance with per-axis scales sigma_t (m), sigma_r (rad)."""
    A = np.random.default_rng(seed).normal(size=(6, 6)) * np.r_[[sigma_t] * 3, [sigma_r] * 3][:, None]
    return A @ A.T / 6


COV_RIG, COV_PH, COV_CAM, COV_REG = cov(2e-5, 1e-4, 1), cov(1e-4, 5e-4, 2), cov(3e-5, 3e-4, 3), cov(8e-5, 4e-4, 4)


def test_exact_inputs_give_x():
    res = hand_eye_from_phantom(T_RIG, COV_RIG, T_PH, COV_PH, T_CAM_PH, COV_CAM, n_samples=0)
    np.testing.assert_allclose(res.X, X_TRUE, atol=1e-9)
    T_marker = random_transform(RNG, 1.0)
    T_marker_ph = geometry.invert_transform(T_marker) @ T_PH
    res4 = hand_eye_from_phantom(T_RIG, COV_RIG, T_marker, COV_PH, T_CAM_PH, COV_CAM, T_marker_phantom=T_marker_ph,
                                 cov_marker_phantom=COV_REG, n_samples=0)
    np.testing.assert_allclose(res4.X, X_TRUE, atol=1e-9)
    assert [c.name for c in res4.analysis.contributions] == ["rig marker", "phantom marker", "phantom registration",
                                                             "surface registration"]
    assert res4.analysis.frame_warnings == []
    np.testing.assert_allclose(res4.analysis.share_translation.sum(), 1.0)


def _sample(T, C, n, rng):
    w, V = np.linalg.eigh(C)
    return geometry.perturb(T, rng.standard_normal((n, 6)) @ (V * np.sqrt(np.clip(w, 0, None))).T)


def test_covariance_matches_monte_carlo():
    """Perturb every input by its covariance, compose with plain matrix inverses, compare the
    scatter of X with the first-order covariance."""
    T_marker = random_transform(RNG, 1.0)
    T_marker_ph = geometry.invert_transform(T_marker) @ T_PH
    res = hand_eye_from_phantom(T_RIG, COV_RIG, T_marker, COV_PH, T_CAM_PH, COV_CAM, T_marker_phantom=T_marker_ph,
                                cov_marker_phantom=COV_REG, n_samples=0)
    rng = np.random.default_rng(5)
    n = 20000
    Xs = (np.linalg.inv(_sample(T_RIG, COV_RIG, n, rng)) @ _sample(T_marker, COV_PH, n, rng)
          @ _sample(T_marker_ph, COV_REG, n, rng) @ np.linalg.inv(_sample(T_CAM_PH, COV_CAM, n, rng)))
    d = geometry.pose_delta(Xs, res.X)
    mc = np.cov(d.T)
    for block in (slice(0, 3), slice(3, 6)):
        ratio = np.trace(mc[block, block]) / np.trace(res.covariance[block, block])
        assert 0.95 < ratio < 1.05, ratio
    np.testing.assert_allclose(mc, res.covariance, atol=0.06 * np.abs(res.covariance).max())


def test_static_pose_averages_and_its_covariance_is_the_scatter_over_n():
    rng = np.random.default_rng(6)
    sig = np.r_[[3e-5] * 3, [2.6e-4] * 3]                       # the sample rig's tracker noise per axis
    means = []
    for _ in range(300):
        T = geometry.perturb(T_RIG, rng.normal(size=(100, 6)) * sig)
        s = static_pose(np.arange(1, 101) * 0.01, T)
        means.append(geometry.pose_delta(s.T, T_RIG))
    assert s.n_samples == 100 and s.n_hidden == 0
    np.testing.assert_allclose(np.sqrt(np.diag(s.covariance)), sig / 10, rtol=0.25)
    np.testing.assert_allclose(np.std(means, axis=0), sig / 10, rtol=0.15)
    exact = static_pose(np.arange(1, 21), np.repeat(T_RIG[None], 20, axis=0))
    np.testing.assert_allclose(exact.T, T_RIG, atol=1e-12)
    assert np.abs(exact.covariance).max() < 1e-20


def test_static_pose_refuses_a_moving_or_hidden_marker():
    t = np.arange(1, 201) * 0.01
    T = np.repeat(T_RIG[None], 200, axis=0)
    T[150:, :3, 3] += [0.002, 0, 0]                            # bumped by 2 mm at 1.5 s
    with pytest.raises(CalibrationError, match=r"rig: the marker moved: .* up to 1\.[0-9]+ mm"):
        static_pose(t, T, name="rig")
    s = static_pose(t, T, window=(0.0, 1.45))                  # before the bump
    assert s.n_samples == 145 and s.spread_translation_m < 1e-12
    T[150:, :3, 3] -= [0.002, 0, 0]
    T[150:, :3, :3] = geometry.so3_exp([0, 0, np.deg2rad(0.5)]) @ T[150:, :3, :3]
    with pytest.raises(CalibrationError, match="moved"):
        static_pose(t, T)
    t_hidden = t.copy()
    t_hidden[::2] = 0.0                                         # stamp 0: never used, counted
    s = static_pose(t_hidden, T, window=(0, 1.45))
    assert s.n_samples == 72 and s.n_hidden == 100
    with pytest.raises(CalibrationError, match=r"only 0 visible samples \(200 hidden, stamp 0\)"):
        static_pose(np.zeros(200), T)
    with pytest.raises(CalibrationError, match="in the window 5.000"):
        static_pose(t, T, window=(5.0, 6.0))
    with pytest.raises(CalibrationError, match="window must run forward"):
        static_pose(t, T, window=(2.0, 1.0))
    assert STATIC_MAX_TRANSLATION_M == 0.5e-3


def test_compare_hand_eye():
    C = np.diag([1e-8, 4e-8, 9e-8, 1e-6, 1e-6, 4e-6])
    delta = np.array([1e-4, -2e-4, 3e-4, 1e-3, 0.0, -2e-3])
    other = geometry.perturb(X_TRUE, delta)
    c = compare_hand_eye(X_TRUE, C, other, C)
    np.testing.assert_allclose(c.delta, -delta, rtol=1e-3, atol=1e-9)
    assert c.translation_m == pytest.approx(np.linalg.norm(delta[:3]))
    assert c.rotation_rad == pytest.approx(np.linalg.norm(delta[3:]), rel=1e-6)
    assert c.mahalanobis == pytest.approx(np.sqrt(delta @ np.linalg.solve(2 * C, delta)), rel=1e-3)
    c1 = compare_hand_eye(X_TRUE, C, other)
    assert not c1.with_other_covariance and c1.mahalanobis == pytest.approx(np.sqrt(2) * c.mahalanobis, rel=1e-3)
    with pytest.raises(CalibrationError):
        compare_hand_eye(X_TRUE, np.eye(5), other)


# --------------------------------------------------------------------------- the CLI on the sample session
@pytest.fixture(scope="module")
def session():
    return rig_session.ensure_sample_session()


@pytest.fixture(scope="module")
def truth(session):
    return yaml.safe_load((session / "ground_truth.yaml").read_text())


@pytest.fixture(scope="module")
def surface_yaml(session, tmp_path_factory):
    """T_left_phantom registered from the sample's ground-truth depth (register surface)."""
    import cv2
    from pipelines.io import write_cloud
    z = np.load(session / "ground_truth" / "surface_depth_left.npy")
    cam = read_camera_yaml(session / "ground_truth" / "left.yaml")
    v, u = np.nonzero(z > 0)
    xy = cv2.undistortPoints(np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    d = tmp_path_factory.mktemp("surface")
    ply = write_cloud(d / "cloud.ply", np.column_stack([xy * z[v, u, None], z[v, u]]))
    out = d / "T_left_phantom.yaml"
    assert main(["register", "surface", str(ply), str(session / "meshes" / "phantom.stl"), "--mesh-units", "mm",
                 "-o", str(out)]) == 0
    return out


def _yaml(path, T, parent, child, covariance=np.diag([1e-8] * 3 + [1e-7] * 3), ttype="rigid"):
    return write_transform_yaml(path, TransformRecord(np.asarray(T), parent, child, covariance=covariance,
                                                      transform_type=ttype))


def test_cli_end_to_end(session, truth, surface_yaml, tmp_path, capsys):
    S = session / "surface"
    X_true = np.array(truth["X_microscope_marker_left"])
    reg = _yaml(tmp_path / "reg.yaml", truth["T_phantommarker_phantom"], "phantom_marker", "phantom")
    he = _yaml(tmp_path / "he.yaml", geometry.perturb(X_true, [2e-4, 0, 0, 0, 0, 0]), "microscope_marker", "left")
    out = tmp_path / "X.yaml"
    assert main(["calibrate", "hand-eye-from-phantom", "--rig", str(S / "Microscope.tum"), "--surface",
                 str(surface_yaml), "--phantom-marker", str(S / "Phantom.tum"), "--registration", str(reg),
                 "--hand-eye", str(he), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    for needle in ("rig marker: mean of", "phantom marker: mean of", "X = T_microscope_marker_left", "σ translation",
                   "share of phantom registration", "share of surface registration", "difference to the hand-eye X",
                   "Mahalanobis distance", "wrote"):
        assert needle in text, needle
    rec = read_transform_yaml(out)
    assert (rec.parent, rec.child, rec.transform_type) == ("microscope_marker", "left", "rigid")
    # the reported difference is this X against the hand-eye X given (0.2 mm off the truth)
    d_he = geometry.pose_error(rec.matrix, read_transform_yaml(he).matrix)
    assert rec.covariance is not None
    assert rec.extra["comparison"]["translation_m"] == pytest.approx(d_he[0], rel=1e-9, abs=1e-12)
    assert rec.extra["comparison"]["rotation_rad"] == pytest.approx(d_he[1], rel=1e-9, abs=1e-12)
    dt, dr = geometry.pose_error(rec.matrix, X_true)
    assert dt < 0.3e-3 and np.degrees(dr) < 0.1, (dt * 1e3, np.degrees(dr))
    # the phantom's pose as one YAML, a window
    ph = _yaml(tmp_path / "ph.yaml", truth["static"]["T_tracker_phantom"], "tracker", "phantom")
    t0 = float(truth["sequences"]["surface"]["tracker_start"])
    assert main(["calibrate", "hand-eye-from-phantom", "--rig", str(S / "Microscope.tum"), "--surface",
                 str(surface_yaml), "--phantom", str(ph), "--window", str(t0), str(t0 + 0.6), "--parent", "mm",
                 "--child", "cam", "-o", str(tmp_path / "X2.yaml")]) == 0
    assert "share of phantom:" in capsys.readouterr().out
    # a marker-frame registration given as --phantom: composed as asked, with a warning naming the way out
    assert main(["calibrate", "hand-eye-from-phantom", "--rig", str(S / "Microscope.tum"), "--surface",
                 str(surface_yaml), "--phantom", str(reg), "-o", str(tmp_path / "X3.yaml")]) == 0
    assert "warning: " + str(reg) + ": parent frame 'phantom_marker', not 'tracker'" in capsys.readouterr().out
    rec2 = read_transform_yaml(tmp_path / "X2.yaml")
    assert (rec2.parent, rec2.child) == ("mm", "cam")
    dt, dr = geometry.pose_error(rec2.matrix, X_true)
    assert dt < 0.3e-3 and np.degrees(dr) < 0.1


def test_cli_bad_inputs(session, truth, surface_yaml, tmp_path, capsys):
    S = session / "surface"
    ph = _yaml(tmp_path / "ph.yaml", truth["static"]["T_tracker_phantom"], "tracker", "phantom")
    t = np.arange(1, 101) * 0.01 + 100.0
    T = np.repeat(np.array(truth["static"]["T_tracker_phantom"])[None], 100, axis=0)
    T[60:, :3, 3] += [0, 0, 0.001]
    moving = write_tum(tmp_path / "moving.tum", t, T)
    hidden = tmp_path / "hidden.tum"
    hidden.write_text("".join("0 0 0 0 0 0 0 0\n" for _ in range(50)))
    affine = _yaml(tmp_path / "affine.yaml", np.diag([1.01, 1, 1, 1]), "tracker", "phantom", ttype="affine")
    nocov = _yaml(tmp_path / "nocov.yaml", truth["static"]["T_tracker_phantom"], "tracker", "phantom", covariance=None)
    base = ["calibrate", "hand-eye-from-phantom", "--surface", str(surface_yaml), "-o", str(tmp_path / "X.yaml")]
    cases = [
        (["--rig", str(moving), "--phantom", str(ph)], r"moving\.tum \(rig marker\): the marker moved"),
        (["--rig", str(hidden), "--phantom", str(ph)], "hidden.tum: no valid pose lines .*50 hidden stamp-0 lines"),
        (["--rig", str(S / "Microscope.tum"), "--phantom", str(affine)], "must be a rigid transform, got .*affine"),
        (["--rig", str(S / "Microscope.tum"), "--phantom", str(nocov)], "nocov.yaml: T_tracker_phantom has no "
                                                                          "covariance"),
        (["--rig", str(S / "Microscope.tum"), "--phantom-marker", str(S / "Phantom.tum")], "go together"),
        (["--rig", str(S / "Microscope.tum"), "--phantom", str(ph), "--window", "1", "2"], "in the window"),
        (["--rig", str(S / "Microscope.tum"), "--phantom-marker", str(S / "Phantom.tum"), "--registration", str(ph)],
         "ph.yaml: parent frame 'tracker': a registration in the tracker frame is T_tracker_phantom, give it as "
         "--phantom"),
    ]
    import re
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and re.search(message, err), err
    assert not (tmp_path / "X.yaml").exists()
