"""Pose refinement against the frames (issue 17): ``pipelines.refine`` and ``ambfpp refine``.

The test session is made from the cached sample session's drilling sequence: its frames
deinterlaced (keep top, as the demo does), its true cameras, a stereo YAML made with
cv2.stereoRectify from them and the true T_left_right, and its true poses as the "chain".
Chain noise is then added (fixed seed) and refinement is judged against the truth.
"""

import csv

import cv2
import numpy as np
import pytest
import yaml

from pipelines import geometry
from pipelines.cli import main
from pipelines.errors import AmbfppError, FileFormatError
from pipelines.io import read_frames_csv, read_session_doc, write_frames_csv
from pipelines.refine import RefineError, RegionParams, View, refine_pose
from pipelines.refine.refine_files import accuracy_vs_truth, add_chain_noise, refine_session
from pipelines.refine.region import (Lines, color_histograms, contour_lines, edge_offsets, line_distributions,
                                     line_posteriors, rebuilt_rows)
from pipelines.samples.refine_demo import median_stats
from pipelines.session import read_session, write_session_yaml

N_FRAMES = 14


@pytest.fixture(scope="module")
def sample():
    from pipelines.samples import rig_session
    return rig_session.ensure_sample_session()


@pytest.fixture(scope="module")
def truth_session(sample, tmp_path_factory):
    """A stereo session of the first N_FRAMES drilling frames with the drill in view, true poses."""
    from pipelines.samples.refine_demo import truth_stereo_session
    root = tmp_path_factory.mktemp("refine_session")
    path = truth_stereo_session(sample, root, N_FRAMES)
    truth = {c: sample / "ground_truth" / f"drilling_{c}_drill.tum" for c in ("left", "right")}
    return path, truth


@pytest.fixture(scope="module")
def noisy_run(truth_session, tmp_path_factory):
    path, truth = truth_session
    out = tmp_path_factory.mktemp("noisy")
    noisy = add_chain_noise(path, out / "session", "drill", 0.3, 0.2, seed=3)
    res = refine_session(noisy, out / "refined", objects=["drill"], prior_sigma_mm=0.3, prior_sigma_deg=0.2,
                         progress=False)
    before = median_stats(accuracy_vs_truth(noisy, "drill", truth))
    after = median_stats(accuracy_vs_truth(res.session_yaml, "drill", truth))
    return res, before, after, noisy


def test_noise_is_mostly_removed(noisy_run):
    """0.3 mm / 0.2° chain noise: refined errors at most half the unrefined ones (issue 17), masks closer
    to the truth. The drill is a surface of revolution: the image does not see the rotation about its
    axis, which only the fusion with the neighbouring frames (smooth_in_time) reduces. Measured here:
    translation 18 %, rotation 39 %, rotation without the axis 26 %, IoU 0.82 → 0.995."""
    res, before, after, _ = noisy_run
    assert res.counts("drill")["refined"] >= N_FRAMES - 1
    assert after["translation_mm"] <= 0.3 * before["translation_mm"]
    assert after["rotation_deg"] <= 0.5 * before["rotation_deg"]
    assert after["rotation_perp_deg"] <= 0.35 * before["rotation_perp_deg"]
    assert after["iou"] > before["iou"] + 0.05 and after["iou"] > 0.98


def test_outputs_read_back(noisy_run):
    """The refined session reads (relative paths resolve), right = T_right_left · left, covariances and CSV."""
    res, _, _, noisy = noisy_run
    s = read_session(res.session_yaml)
    src = read_session(noisy)
    T_rl = np.asarray(s.stereo["T_right_left"])
    L, R = s.cameras["left"].poses["drill"], s.cameras["right"].poses["drill"]
    ok = np.isfinite(L[:, 0, 0])
    assert np.allclose(R[ok], T_rl @ L[ok], atol=1e-9)
    assert np.array_equal(np.isfinite(src.cameras["left"].poses["drill"][:, 0, 0]), ok)
    assert np.allclose(s.cameras["left"].poses["phantom"], src.cameras["left"].poses["phantom"], equal_nan=True)
    cov = np.load(res.out_dir / "covariance" / "left_drill.npy")
    assert cov.shape == (len(L), 6, 6) and np.all(np.linalg.eigvalsh(cov[ok]) > 0)
    prior = np.diag([3e-4 ** 2] * 3 + [np.radians(0.2) ** 2] * 3)
    # the image observes everything but the rotation about the drill's axis, which the prior alone
    # holds: at the first and last frame the posterior keeps the prior's variance there; between them
    # the fusion with the quadratic fit of the neighbours (smooth_in_time, ±4 frames) brings it to about
    # 0.3 of the prior's (0.26 for a fit without motion error)
    axis = L[ok][:, :3, 2]
    var_axis = np.einsum("ni,nij,nj->n", axis, cov[ok][:, 3:, 3:], axis)
    assert np.all(var_axis[[0, -1]] > 0.8 * prior[3, 3])
    assert np.all(var_axis[1:-1] < 0.5 * prior[3, 3]) and np.all(var_axis > 0.2 * prior[3, 3])
    assert np.all(np.trace(cov[ok][:, :3, :3], axis1=1, axis2=2) < 0.6 * np.trace(prior[:3, :3]))
    rows = list(csv.DictReader(open(res.out_dir / "refine.csv")))
    assert len(rows) == len(L) and [r["status"] == "absent" for r in rows] == list(~ok)
    assert all(float(r["iou_after_left"]) >= float(r["iou_before_left"]) - 0.02 for r in rows if r["status"] == "refined")
    n = res.counts("drill")["refined"]
    assert n == sum(r["status"] == "refined" for r in rows)                 # the CSV says what the result says
    assert (res.out_dir / "corrections.png").stat().st_size > 1000
    assert f"drill: {n} frames refined" in (res.out_dir / "report.md").read_text()


def test_clean_chain_is_not_made_worse(truth_session, tmp_path):
    """A chain with a small constant error (like a hand-eye offset) and no added noise, prior of its size:
    refinement does not make the median translation or IoU worse. Measured: translation 0.094 → 0.044 mm,
    IoU 0.962 → 0.996; rotation 0.0206 → 0.0221°: the chain's 0.02° is at the image's own floor (from the
    true pose the refinement lands 0.025° away, from the frames' aliasing), so the rotation may rise by a
    few per cent."""
    path, truth = truth_session
    s = read_session(path)
    T_rl = np.asarray(s.stereo["T_right_left"])
    doc = read_session_doc(path)
    from pipelines.io import write_tum
    bias = np.r_[0.06e-3, -0.07e-3, 0.02e-3, np.radians([0.015, -0.01, 0.01])]
    for cam in ("left", "right"):
        c = s.cameras[cam]
        L = s.cameras["left"].poses["drill"]
        ok = np.isfinite(L[:, 0, 0])
        T = geometry.perturb(L[ok], bias)
        T = T if cam == "left" else T_rl @ T
        doc["poses"][cam]["drill"] = str(write_tum(tmp_path / f"{cam}_drill.tum", c.times[ok], T))
    biased = write_session_yaml(tmp_path / "biased" / "session.yaml", doc)
    res = refine_session(biased, tmp_path / "out", objects=["drill"], prior_sigma_mm=0.05, prior_sigma_deg=0.03,
                         progress=False)
    before = median_stats(accuracy_vs_truth(biased, "drill", truth))
    after = median_stats(accuracy_vs_truth(res.session_yaml, "drill", truth))
    assert res.counts("drill")["refined"] >= N_FRAMES - 1
    assert after["translation_mm"] <= before["translation_mm"]
    assert after["rotation_deg"] <= 1.1 * before["rotation_deg"]
    assert after["iou"] >= before["iou"]


def test_occluded_frame_is_flagged_and_keeps_the_chain_pose(truth_session, tmp_path):
    """A skin-coloured blob over the bur and shank in both views: flagged, the chain's pose stays."""
    path, truth = truth_session
    s = read_session(path)
    i = 3
    noisy = add_chain_noise(path, tmp_path / "noisy", "drill", 0.3, 0.2, seed=5)
    ns = read_session(noisy)
    doc = read_session_doc(noisy)
    rng = np.random.default_rng(0)
    for cam in ("left", "right"):
        c = s.cameras[cam]
        files = [str(f) for f in c.files]
        img = cv2.imread(files[i])
        tip = ns.cameras[cam].poses["drill"][i] @ np.array([0, 0, 0.15, 1.0])
        uv, _ = cv2.projectPoints(tip[None, :3], np.zeros(3), np.zeros(3), c.model.K, c.model.dist)
        u, v = uv.ravel()
        blob = np.zeros(img.shape[:2], np.uint8)
        cv2.ellipse(blob, (int(u), int(v) - 50), (75, 110), 15, 0, 360, 255, -1)
        skin = np.clip(np.array([120, 150, 215]) + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
        img[blob > 0] = skin[blob > 0]
        files[i] = str(tmp_path / f"{cam}_occluded.png")
        cv2.imwrite(files[i], img)
        write_frames_csv(tmp_path / f"{cam}_frames.csv", files, c.times)
        doc["cameras"][cam]["frames"] = str(tmp_path / f"{cam}_frames.csv")
    occ = write_session_yaml(tmp_path / "occluded" / "session.yaml", doc)
    res = refine_session(occ, tmp_path / "out", objects=["drill"], progress=False, frames=[i - 1, i, i + 1])
    row = {r["frame"]: r for r in res.rows}
    assert row[i]["status"] == "kept", row[i]
    assert row[i - 1]["status"] == row[i + 1]["status"] == "refined"
    out = read_session(res.session_yaml)
    assert np.allclose(out.cameras["left"].poses["drill"][i], ns.cameras["left"].poses["drill"][i], atol=1e-9)
    assert np.allclose(out.cameras["right"].poses["drill"][i], ns.cameras["right"].poses["drill"][i], atol=1e-9)
    assert not np.allclose(out.cameras["left"].poses["drill"][i + 1], ns.cameras["left"].poses["drill"][i + 1])
    assert f"- frame {i} drill: {row[i]['reason']}" in (res.out_dir / "report.md").read_text()


def test_region_model_on_a_disc():
    """Lines of an anti-aliased disc: contour points on the circle, offsets unbiased, and a Newton step from a
    shifted pose returns to the disc (a pinhole camera, a flat disc facing it)."""
    H, W = 480, 640
    K = np.array([[1800.0, 0, 320], [0, 1800, 240], [0, 0, 1]])
    rad_m, z = 0.01, 0.25
    yy, xx = np.mgrid[0:H, 0:W]
    ss = (np.arange(6) + 0.5) / 6 - 0.5

    def image_of(cx, cy):
        r = rad_m * K[0, 0] / z
        cov = sum(((xx + a - cx) ** 2 + (yy + b - cy) ** 2 < r ** 2) for a in ss for b in ss) / 36.0
        img = np.zeros((H, W, 3), np.uint8)
        img[..., 1] = np.rint(60 + 150 * cov)
        img[..., 2] = np.rint(200 - 150 * cov)
        img[..., 0] = 90
        return img

    def render(T):
        c = K @ T[:3, 3] / T[2, 3]
        r = rad_m * K[0, 0] / T[2, 3]
        ids = (((xx - c[0]) ** 2 + (yy - c[1]) ** 2) < r ** 2).astype(np.uint16)
        return [(ids, np.where(ids > 0, T[2, 3], 0).astype(np.float32))]

    T_true = geometry.make_transform(t=[0.001, -0.002, z])
    img = image_of(*(K @ T_true[:3, 3] / z)[:2])
    ids, depth = render(T_true)[0]
    lines = contour_lines(ids, depth, 1, K, np.zeros(5))
    c = (K @ T_true[:3, 3] / z)[:2]
    r_px = rad_m * K[0, 0] / z
    assert len(lines) > 100
    assert abs(np.mean(np.hypot(*(lines.center - c).T) - r_px)) < 0.05
    model = color_histograms(img, lines, ids, 1)
    stats = line_distributions(img, model, lines, 1, RegionParams())
    assert abs(np.mean(stats.mean)) < 0.1 and np.all(stats.variance > 0)
    # the colour edge of the disc blurred by a lens (σ 1.2 px), lines moved 0.4 px outward: found 0.4 px inward
    blurred = cv2.GaussianBlur(img, (0, 0), 1.2)
    moved = Lines(lines.center + 0.4 * lines.normal, lines.normal, lines.point, lines.inside, lines.outside)
    off, ok = edge_offsets(blurred, moved, RegionParams())
    edge_r = np.hypot(*(moved.center + off[:, None] * moved.normal - c).T)
    assert ok.mean() > 0.95 and abs(np.median(off[ok]) + 0.4) < 0.05 and abs(np.mean(edge_r[ok]) - r_px) < 0.03
    assert not edge_offsets(np.full_like(img, 90), moved, RegionParams())[1].any()     # no contrast: no edge
    T0 = geometry.perturb(T_true, [3e-4, -2e-4, 0, 0, 0, 0])
    # a flat disc seen face on: rotations are unobservable, the prior holds them
    cov = np.diag([1e-6] * 3 + [1e-8] * 3)
    res = refine_pose([View(img, K, np.zeros(5), np.eye(4), "cam")], T0, cov, render, 1)
    assert res.refined, res.reason
    assert np.linalg.norm(res.T[:2, 3] - T_true[:2, 3]) < 2e-5      # 20 µm = 0.14 px, from 0.36 mm
    assert res.covariance[0, 0] < 1e-2 * cov[0, 0]
    assert res.covariance[2, 2] > 10 * res.covariance[0, 0]      # depth from the disc's size only: weaker


def test_deinterlaced_frames_are_read_on_their_kept_rows(truth_session, sample):
    """The test session's frames are the deinterlacer's (keep top): detected as such, the raw interlaced frame and
    a bottom-kept one are told apart; with the kept field given, the lines read the even rows only (a change of the
    odd rows changes nothing) and agree with all rows where the image has no vertical detail."""
    from pipelines.video.deinterlace import deinterlace
    path, _ = truth_session
    f = read_session(path).cameras["left"].files[0]
    img = cv2.imread(str(f))
    raw = cv2.imread(str(sample / "drilling" / "left" / f.name))
    assert rebuilt_rows(img) == 0 and rebuilt_rows(raw) is None and rebuilt_rows(deinterlace(raw, "bottom")) == 1
    assert rebuilt_rows(np.zeros((480, 640, 3), np.uint8)) is None          # flat: nothing to tell
    rng = np.random.default_rng(1)
    c = rng.uniform([50, 50], [590, 430], (40, 2))
    nrm = rng.normal(size=(40, 2))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    t = np.arange(-6, 6.01, 0.5)
    from pipelines.refine.region import ColorModel
    lut = rng.uniform(0, 1, (1, 16 ** 3)).astype(np.float32)
    model = ColorModel(np.zeros(16 ** 3), np.zeros(16 ** 3), lut, 16)
    other = img.copy()
    other[1::2] = 255 - other[1::2]
    a = line_posteriors(img, model, c, nrm, t, field=0)
    assert np.allclose(a, line_posteriors(other, model, c, nrm, t, field=0))
    assert not np.allclose(line_posteriors(img, model, c, nrm, t), line_posteriors(other, model, c, nrm, t))
    stripes = np.repeat(rng.integers(0, 256, (1, 640, 3), np.uint8), 480, axis=0)
    assert np.allclose(line_posteriors(stripes, model, c, nrm, t, field=0), line_posteriors(stripes, model, c, nrm, t))


def test_bad_inputs(truth_session, tmp_path):
    path, _ = truth_session
    with pytest.raises(RefineError, match="no object 'saw'.*drill, phantom"):
        refine_session(path, tmp_path / "a", objects=["saw"], progress=False)
    doc = read_session_doc(path)
    del doc["stereo"]
    mono = write_session_yaml(tmp_path / "mono" / "session.yaml", doc)
    with pytest.raises(RefineError, match="no stereo YAML"):
        refine_session(mono, tmp_path / "b", objects=["drill"], stereo=True, progress=False)
    doc = read_session_doc(path)
    files, times = read_frames_csv(doc["cameras"]["left"]["frames"])
    files = [str(tmp_path / "missing.png") if k == 2 else str(f) for k, f in enumerate(files)]
    gone = write_frames_csv(tmp_path / "frames.csv", files, times)
    doc["cameras"]["left"]["frames"] = str(gone)
    missing = write_session_yaml(tmp_path / "missing" / "session.yaml", doc)
    with pytest.raises(FileFormatError, match="missing.png"):
        refine_session(missing, tmp_path / "c", objects=["drill"], progress=False)
    with pytest.raises(RefineError, match="sigmas must be finite and > 0"):
        refine_session(path, tmp_path / "d", objects=["drill"], prior_sigma_mm=0.0, progress=False)
    with pytest.raises(RefineError, match="input session's folder"):
        refine_session(path, path.parent, objects=["drill"], progress=False)
    with pytest.raises(AmbfppError):
        refine_pose([], np.eye(4), np.zeros((6, 6)), lambda T: [], 1)
    with pytest.raises(RefineError, match="edge_plateau_px < edge_band_px"):
        RegionParams(edge_plateau_px=9.0)


def test_cli(truth_session, tmp_path, capsys):
    path, _ = truth_session
    chain = tmp_path / "chain.yaml"
    chain.write_text(yaml.safe_dump({"units": "mm", "links": [
        {"name": "camera_to_drill", "matrix": np.eye(4).tolist(), "sigma_translation_mm": 0.1,
         "sigma_rotation_deg": 0.05}]}))
    rc = main(["refine", str(path), "--out", str(tmp_path / "out"), "--objects", "drill", "--chain", str(chain),
               "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0 and "views left/right" in text
    import re
    assert re.search(rf"drill: ({N_FRAMES - 1}|{N_FRAMES}) frames refined, [01] kept", text), text
    assert (tmp_path / "out" / "session.yaml").exists()
    rc = main(["refine", str(path), "--out", str(tmp_path / "o2"), "--objects", "saw", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "no object 'saw'" in err and "Traceback" not in err
    rc = main(["refine", str(path), "--out", str(tmp_path / "o3"), "--chain", str(tmp_path / "nope.yaml"),
               "--no-progress"])
    assert rc == 2 and "nope.yaml" in capsys.readouterr().err


def test_the_temporal_fusion_acts_where_the_image_saw_little():
    """smooth_in_time on a drill rolling about its axis with constant angular acceleration: the roll's
    per-frame noise (a direction only the prior held) falls by about the Savitzky–Golay factor and its
    variance to the two-measurement value P·C_p / (P + C_p), C_p = 0.343 P + q (a quadratic fit's
    prediction from ±4 neighbours: Σh² = 708 / 2064); translations moving linearly and the frames without
    neighbours on both sides stay as they were; a posterior that saw everything keeps its poses to
    1 % of the neighbours' disagreement."""
    from pipelines.refine.temporal import motion_covariance, smooth_in_time
    rng = np.random.default_rng(11)
    n = 40
    frames = np.arange(n)
    roll = np.radians(0.5 * frames + 0.02 * frames ** 2)              # about the object's z axis
    R0 = geometry.so3_exp([0.4, -0.3, 0.2])
    truth = np.array([geometry.make_transform(R0 @ geometry.so3_exp([0, 0, r]), [0.01 * k, 0.0, 0.25])
                      for k, r in enumerate(roll)])
    P = np.radians(0.2) ** 2
    noisy, covs = [], []
    for T in truth:
        a = T[:3, 2]
        noisy.append(geometry.perturb(T, np.r_[0, 0, 0, a * rng.normal(0, np.radians(0.2))]))
        C = np.diag([1e-5 ** 2] * 3 + [np.radians(0.005) ** 2] * 3)
        C[3:, 3:] += P * np.outer(a, a)                                    # unobserved along the axis
        covs.append(C)
    noisy, covs = np.array(noisy), np.array(covs)
    Q = motion_covariance(1e-4, 1e-4)
    T2, C2 = smooth_in_time(frames, noisy, covs, 4, Q)
    err = lambda T: np.degrees(geometry.pose_error(T, truth)[1])       # noqa: E731
    assert np.median(err(T2)[4:-4]) < 0.6 * np.median(err(noisy)[4:-4])
    assert np.array_equal(T2[0], noisy[0]) and np.array_equal(T2[-1], noisy[-1])
    assert np.allclose(T2[:, :3, 3], noisy[:, :3, 3], atol=1e-12)
    a = truth[20, :3, 2]
    cp = 708 / 2064 * (a @ covs[20, 3:, 3:] @ a) + np.radians(1e-4) ** 2
    assert a @ C2[20, 3:, 3:] @ a == pytest.approx((a @ covs[20, 3:, 3:] @ a) * cp / (a @ covs[20, 3:, 3:] @ a + cp),
                                                    rel=1e-3)
    seen = np.repeat(np.diag([1e-5 ** 2] * 3 + [np.radians(0.005) ** 2] * 3)[None], n, axis=0)
    T3, C3 = smooth_in_time(frames, noisy, seen, 4)
    moved = np.degrees(geometry.pose_error(T3, noisy)[1])
    assert moved[4:-4].max() < 0.02 * err(noisy).max()
    assert np.all(np.linalg.eigvalsh(C3) > 0)


def test_the_temporal_fusion_fits_in_time():
    """With an uneven frame rate (a dropped frame's gap) a roll quadratic in time passes the fusion
    unchanged when the frames' times are given; fitted on frame indices it would be bent."""
    from pipelines.refine.temporal import motion_covariance, smooth_in_time
    frames = np.arange(20)
    times = frames / 30.0 + np.where(frames >= 10, 1 / 30.0, 0.0)     # one frame dropped before frame 10
    roll = np.radians(30.0 * times + 40.0 * times ** 2)
    R0 = geometry.so3_exp([0.4, -0.3, 0.2])
    T = np.array([geometry.make_transform(R0 @ geometry.so3_exp([0, 0, r]), [0.0, 0.0, 0.25]) for r in roll])
    a = R0[:, 2]
    C = np.diag([1e-5 ** 2] * 3 + [np.radians(0.005) ** 2] * 3)
    C[3:, 3:] += np.radians(0.2) ** 2 * np.outer(a, a)
    covs = np.repeat(C[None], len(frames), axis=0)
    Q = motion_covariance(1e-4, 1e-4)
    err = lambda X: np.degrees(geometry.pose_error(X, T)[1])          # noqa: E731
    assert err(smooth_in_time(frames, T, covs, 4, Q, times=times)[0]).max() < 1e-6
    assert err(smooth_in_time(frames, T, covs, 4, Q)[0]).max() > 1e-3
