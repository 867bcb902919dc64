"""Stereo surface reconstruction (``ambfpp register stereo-surface``, issue 16): rectification, SGBM
with the left–right check, the sub-pixel refinement, points in the left camera frame, and the files.

Three kinds of input, each with its exact ground truth:

* a synthetic scene ray-cast here through OpenCV's own lens model (cv2.undistortPoints): a tilted
  textured plane with a textured rectangle 25 mm in front of it (so a real occlusion), rendered
  3×3 supersampled with the sample rig's cameras (K, distortion, T_left_right); its depth and its
  occluded pixels (left pixels whose point the right camera cannot see) are computed exactly;
* the sample stereo view (pipelines.samples.surface_view.render_stereo_view) of the textured
  phantom, rendered by the sample session's renderer with its noise;
* the sample session's ``surface`` sequence (4 frames) through the command line, with the stereo
  YAML made here by cv2.stereoRectify from the true cameras and T_left_right.

The stereo YAML's R, T map left → right (``p_right = R p_left + T``), the inverse of T_left_right.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipelines import geometry as g
from pipelines.camera import stereo_surface as ss
from pipelines.cli import main
from pipelines.errors import CameraError
from pipelines.io import (CameraModel, read_camera_yaml, read_cloud, write_camera_yaml, write_frames_csv,
                          write_stereo_yaml)
from pipelines.samples.rig import scene as sc

W, H = sc.IMAGE_SIZE


# --------------------------------------------------------------------------- helpers
def stereo_doc(left, right, T_left_right, alpha=-1.0):
    """A stereo YAML document from true cameras, as ``calibrate stereo`` writes one."""
    from pipelines.camera.calibrate import stereo_doc_from_cameras
    return stereo_doc_from_cameras(left, right, g.invert_transform(T_left_right), alpha)


def rig_cameras():
    return (CameraModel(sc.LEFT.K, sc.LEFT.dist, W, H, name="left"),
            CameraModel(sc.RIGHT.K, sc.RIGHT.dist, W, H, name="right"))


def depth_errors_mm(depth, truth, mask):
    """|depth − truth| (mm) where both exist and ``mask``; and the fraction of ``mask`` covered."""
    k = (depth > 0) & (truth > 0) & mask
    return np.abs(depth[k] - truth[k]) * 1e3, k.sum() / max(mask.sum(), 1)


def noisy(img, sigma, rng):
    return np.clip(np.rint(img + rng.normal(0.0, sigma, img.shape)), 0, 255).astype(np.uint8)


class Plane:
    """A textured rectangle: centre o, unit axes a1, a2 (left camera frame, m), half sizes h1, h2,
    a band-limited random texture of 0.05 mm texels."""

    TEXEL = 5e-5

    def __init__(self, o, a1, a2, h1, h2, seed):
        self.o = np.asarray(o, float)
        self.a1 = np.asarray(a1, float) / np.linalg.norm(a1)
        self.a2 = np.asarray(a2, float) / np.linalg.norm(a2)
        self.a2 -= self.a1 * (self.a1 @ self.a2)
        self.a2 /= np.linalg.norm(self.a2)
        self.n, self.h1, self.h2 = np.cross(self.a1, self.a2), h1, h2
        rng = np.random.default_rng(seed)
        shape = (int(2 * h2 / self.TEXEL), int(2 * h1 / self.TEXEL))
        t = sum(cv2.GaussianBlur(rng.normal(size=shape), (0, 0), s) * s for s in (1.5, 3.0, 6.0))
        self.tex = np.clip(128 + 40 * (t - t.mean()) / t.std(), 0, 255).astype(np.float32)


def cast(planes, C, D):
    """Nearest hit of rays C + t D (D (N, 3)) on the planes: (t, s1, s2, plane index or −1)."""
    best = np.full(len(D), np.inf)
    s1b, s2b, idx = np.zeros(len(D)), np.zeros(len(D)), np.full(len(D), -1)
    for k, p in enumerate(planes):
        with np.errstate(all="ignore"):
            t = ((p.o - C) @ p.n) / (D @ p.n)
        P = C + t[:, None] * D
        s1, s2 = (P - p.o) @ p.a1, (P - p.o) @ p.a2
        hit = (t > 0) & (np.abs(s1) <= p.h1) & (np.abs(s2) <= p.h2) & (t < best)
        best[hit], s1b[hit], s2b[hit], idx[hit] = t[hit], s1[hit], s2[hit], k
    return best, s1b, s2b, idx


def pixel_rays(cam, T_left_cam, uv):
    """Rays (origin, directions (N, 3)) in the left frame of the distorted pixels uv of ``cam``."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, criteria=crit).reshape(-1, 2)
    return T_left_cam[:3, 3], np.column_stack([xy, np.ones(len(xy))]) @ T_left_cam[:3, :3].T


def render(planes, cam, T_left_cam, ss_=3, background=20.0):
    """The planes seen by ``cam`` (float gray (H, W)), ``ss_``×``ss_`` supersampled, bicubic texture."""
    u = (np.arange(W * ss_) + 0.5) / ss_ - 0.5
    v = (np.arange(H * ss_) + 0.5) / ss_ - 0.5
    U, V = np.meshgrid(u, v)
    C, D = pixel_rays(cam, T_left_cam, np.column_stack([U.ravel(), V.ravel()]))
    _, s1, s2, idx = cast(planes, C, D)
    img = np.full(len(D), background, np.float32)
    for k, p in enumerate(planes):
        m = idx == k
        n, w = int(m.sum()), 1024
        rows = -(-n // w)
        mx, my = np.zeros(rows * w, np.float32), np.zeros(rows * w, np.float32)
        mx[:n], my[:n] = (s1[m] + p.h1) / p.TEXEL - 0.5, (s2[m] + p.h2) / p.TEXEL - 0.5
        img[m] = cv2.remap(p.tex, mx.reshape(rows, w), my.reshape(rows, w), cv2.INTER_CUBIC).ravel()[:n]
    return img.reshape(H, ss_, W, ss_).mean(axis=(1, 3))


@pytest.fixture(scope="module")
def planes_scene():
    """The synthetic scene: images (noise-free float), true depth, plane index and occluded pixels."""
    left, right = rig_cameras()
    T_lr = sc.T_LEFT_RIGHT
    planes = [Plane([0.004, -0.002, 0.225], [1, 0, 0.1], [0, 1, 0.05], 0.012, 0.008, 1),
              Plane([0.0, 0.0, 0.25], [1, 0, 0.15], [0, 1, -0.1], 0.035, 0.03, 0)]
    il, ir = render(planes, left, np.eye(4)), render(planes, right, T_lr)
    U, V = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    C, D = pixel_rays(left, np.eye(4), np.column_stack([U.ravel(), V.ravel()]))
    t, _, _, idx = cast(planes, C, D)
    hit = idx >= 0
    P = C + np.where(hit, t, 1.0)[:, None] * D
    z = np.where(hit, P[:, 2], 0.0)
    Cr = T_lr[:3, 3]
    dist = np.linalg.norm(P - Cr, axis=1)
    tr, _, _, _ = cast(planes, np.broadcast_to(Cr, P.shape), (P - Cr) / dist[:, None])
    occluded = hit & (tr < dist - 1e-7)
    rect = ss.rectification_from_calibration(stereo_doc(left, right, T_lr), left, right)
    z, occluded = z.reshape(H, W), occluded.reshape(H, W)
    return dict(left=il, right=ir, depth=z, index=idx.reshape(H, W), occluded=occluded,
                visible=(z > 0) & ~occluded, rect=rect, cameras=(left, right))


@pytest.fixture(scope="module")
def view():
    from pipelines.samples.surface_view import render_stereo_view
    v = render_stereo_view(distance_m=0.25, n_frames=4, seed=0)
    rect = ss.rectification_from_calibration(stereo_doc(v.cameras["left"], v.cameras["right"], v.T_left_right),
                                             v.cameras["left"], v.cameras["right"])
    one = ss.reconstruct_surface(rect, v.left[:1], v.right[:1])
    return dict(view=v, rect=rect, one=one)


# --------------------------------------------------------------------------- accuracy
def test_synthetic_planes_depth_error_and_coverage(planes_scene):
    s = planes_scene
    rng = np.random.default_rng(1)
    surf = ss.reconstruct_surface(s["rect"], [noisy(s["left"], 2.0, rng)], [noisy(s["right"], 2.0, rng)])
    e, covered = depth_errors_mm(surf.depth_map(), s["depth"], s["visible"])
    # measured: median 0.022 mm, p95 0.07 mm, 97 % of the visible plane pixels
    assert np.median(e) <= 0.05 and np.percentile(e, 95) <= 0.2, (np.median(e), np.percentile(e, 95))
    assert covered >= 0.95
    assert surf.coarse and surf.min_disparity <= s["rect"].disparity_for_depth(0.258)
    assert surf.min_disparity + surf.num_disparities >= s["rect"].disparity_for_depth(0.2234)


def test_sample_view_meets_the_depth_targets_at_250_mm(view):
    """Target of issue 16: median ≤ 0.1 mm, p95 ≤ 0.5 mm over the phantom at 0.25 m (one noisy frame)."""
    v = view["view"]
    e, covered = depth_errors_mm(view["one"].depth_map(), v.depth_left, v.phantom_mask_left)
    # measured: median 0.067 mm, p95 0.27 mm, 96 % of the phantom's pixels
    assert np.median(e) <= 0.1 and np.percentile(e, 95) <= 0.4, (np.median(e), np.percentile(e, 95))
    assert covered >= 0.9


def test_refinement_removes_sgbm_pixel_locking(view):
    v = view["view"]
    plain = ss.reconstruct_surface(view["rect"], v.left[:1], v.right[:1], ss.StereoSurfaceOptions(refine=False))
    e_plain, _ = depth_errors_mm(plain.depth_map(), v.depth_left, v.phantom_mask_left)
    e_ref, _ = depth_errors_mm(view["one"].depth_map(), v.depth_left, v.phantom_mask_left)
    # measured: 0.164 mm with SGBM's 1/16 px alone, 0.067 mm refined
    assert np.median(e_plain) >= 1.8 * np.median(e_ref), (np.median(e_plain), np.median(e_ref))
    # SGBM's values are multiples of 1/16 px; the refined ones are not
    d = plain.disparity[plain.valid]
    assert np.allclose(d * 16, np.rint(d * 16))
    r = view["one"].disparity[view["one"].valid]
    assert np.mean(np.abs(r * 16 - np.rint(r * 16)) > 0.05) > 0.5


@pytest.mark.parametrize("combine", ss.COMBINE)
def test_four_noisy_frames_beat_one(planes_scene, combine):
    s = planes_scene
    rng = np.random.default_rng(2)
    lefts = [noisy(s["left"], 8.0, rng) for _ in range(4)]
    rights = [noisy(s["right"], 8.0, rng) for _ in range(4)]
    opts = ss.StereoSurfaceOptions(combine=combine, min_depth_m=0.2, max_depth_m=0.3)
    e1, _ = depth_errors_mm(ss.reconstruct_surface(s["rect"], lefts[:1], rights[:1], opts).depth_map(), s["depth"],
                            s["visible"])
    four = ss.reconstruct_surface(s["rect"], lefts, rights, opts)
    e4, _ = depth_errors_mm(four.depth_map(), s["depth"], s["visible"])
    # measured (σ = 8 grey levels): median 0.046 → 0.029 mm (median of frames), 0.028 mm (mean image)
    assert np.median(e4) <= 0.75 * np.median(e1), (np.median(e1), np.median(e4))
    assert four.n_frames == 4
    if combine == "median":
        assert four.frames_valid.max() == 4 and np.nanmax(four.spread) > 0


def test_four_frames_of_the_sample_view_beat_one(view):
    v = view["view"]
    four = ss.reconstruct_surface(view["rect"], v.left, v.right)
    e4, _ = depth_errors_mm(four.depth_map(), v.depth_left, v.phantom_mask_left)
    e1, _ = depth_errors_mm(view["one"].depth_map(), v.depth_left, v.phantom_mask_left)
    assert np.median(e4) < np.median(e1), (np.median(e1), np.median(e4))      # measured 0.067 → 0.060 mm


def test_left_right_check_removes_wrong_points_at_the_occlusion(planes_scene):
    """The rectangle 25 mm in front of the plane hides a band of it from the right camera. SGBM's
    uniqueness leaves most of that band without disparity; of what it matched, the left–right check
    removes points whose error is far above the kept ones'; and the final cloud holds almost nothing
    of the occluded band."""
    s = planes_scene
    rect = s["rect"]
    rng = np.random.default_rng(3)
    a, b = noisy(s["left"], 2.0, rng), noisy(s["right"], 2.0, rng)
    Lr, Rr = rect.rectify(a, "left"), rect.rectify(b, "right")
    lo, num = ss.disparity_range(rect, Lr, Rr)
    d = ss.match_pair(Lr, Rr, lo, num)

    # each left pixel with its nearest rectified pixel's SGBM disparity, reprojected on its own ray
    grid = rect.left_pixels_rectified().reshape(-1, 2)
    near = np.clip(np.rint(grid).astype(int), 0, [rect.size[0] - 1, rect.size[1] - 1])
    raw, rejected = d.raw[near[:, 1], near[:, 0]], d.lr_rejected[near[:, 1], near[:, 0]]
    ok = np.isfinite(raw) & (s["depth"].ravel() > 0)
    z = (ss.reproject(grid[ok, 0], grid[ok, 1], raw[ok], rect.Q) @ rect.R1)[:, 2]
    err = np.abs(z - s["depth"].ravel()[ok]) * 1e3
    removed, kept = err[rejected[ok]], err[~rejected[ok]]
    # measured: removed 311 points, median 8.3 mm, 58 % beyond 1 mm; kept median 0.15 mm, 0.12 % beyond 1 mm
    assert len(removed) >= 50
    assert np.median(removed) >= 10 * np.median(kept), (np.median(removed), np.median(kept))
    assert np.mean(removed > 1.0) >= 0.4 and np.mean(kept > 1.0) <= 0.01
    surf = ss.reconstruct_surface(rect, [a], [b])
    occ = s["occluded"]
    assert occ.sum() > 1000
    assert np.mean(surf.depth_map()[occ] > 0) <= 0.05                 # measured 1.1 %


def test_confidence_ranks_the_errors(view):
    v, one = view["view"], view["one"]
    u, vv = one.pixels[:, 0].astype(int), one.pixels[:, 1].astype(int)
    on = v.phantom_mask_left[vv, u]
    err = np.abs(one.points[on, 2] - v.depth_left[vv[on], u[on]]) * 1e3
    c = one.confidence[on]
    hi = c > np.median(c)
    # measured: 0.056 mm for the more confident half, 0.081 mm for the other
    assert np.median(err[hi]) <= 0.85 * np.median(err[~hi]), (np.median(err[hi]), np.median(err[~hi]))
    # the refinement's σ along the ray is of the size of the errors (measured medians 0.06 and 0.067 mm)
    ratio = np.median(one.sigma_m[on]) * 1e3 / np.median(err)
    assert 0.5 <= ratio <= 2.0, ratio


# --------------------------------------------------------------------------- geometry
def test_points_project_onto_their_pixels(view):
    one, cam = view["one"], view["view"].cameras["left"]
    uv, _ = cv2.projectPoints(one.points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    err = np.linalg.norm(uv.reshape(-1, 2) - one.pixels, axis=1)
    assert err.max() <= 0.05, err.max()


def test_reprojection_is_cv2_reprojectImageTo3D(view):
    one, rect = view["one"], view["rect"]
    disp = np.where(one.valid, one.disparity, 0.0).astype(np.float32)
    cv_pts = cv2.reprojectImageTo3D(disp, rect.Q)
    ys, xs = np.nonzero(one.valid)
    ours = ss.reproject(xs.astype(float), ys.astype(float), one.disparity[ys, xs], rect.Q)
    np.testing.assert_allclose(ours, cv_pts[ys, xs], rtol=1e-5, atol=1e-8)


def test_depth_range_and_q_agree(view):
    rect = view["rect"]
    for z in (0.2, 0.25, 0.3):
        d = rect.disparity_for_depth(z)
        p = ss.reproject(np.array([rect.P1[0, 2]]), np.array([rect.P1[1, 2]]), np.array([d]), rect.Q)
        assert abs(p[0, 2] - z) < 1e-12
    lo, num = ss.disparity_range(rect, options=ss.StereoSurfaceOptions(min_depth_m=0.2, max_depth_m=0.3))
    assert num % 16 == 0 and lo <= rect.disparity_for_depth(0.3) and lo + num >= rect.disparity_for_depth(0.2)


def test_full_canvas_keeps_the_whole_left_image(planes_scene):
    """CALIB_ZERO_DISPARITY with toed-in cameras crops the right side of the rectified left image;
    the full canvas (default) keeps it, and both give the same depths where both have one."""
    s = planes_scene
    left, right = s["cameras"]
    rng = np.random.default_rng(4)
    a, b = noisy(s["left"], 2.0, rng), noisy(s["right"], 2.0, rng)
    cal = ss.rectification_from_calibration(stereo_doc(left, right, sc.T_LEFT_RIGHT), left, right, canvas="calibration")
    d_cal = ss.reconstruct_surface(cal, [a], [b]).depth_map()
    d_full = ss.reconstruct_surface(s["rect"], [a], [b]).depth_map()
    assert (d_full > 0).sum() >= 1.05 * (d_cal > 0).sum()            # measured 216 176 vs 188 488 points
    both = (d_full > 0) & (d_cal > 0)
    assert np.median(np.abs(d_full[both] - d_cal[both])) * 1e3 <= 0.03
    # the full canvas builds its Q from its own projections with q_matrix: the formula gives the calibration's Q
    np.testing.assert_allclose(ss.q_matrix(cal.P1, cal.P2), cal.Q, rtol=1e-9, atol=1e-12)


def test_roi_limits_the_points(planes_scene):
    s = planes_scene
    rng = np.random.default_rng(5)
    roi = (200, 150, 400, 300)
    surf = ss.reconstruct_surface(s["rect"], [noisy(s["left"], 2.0, rng)], [noisy(s["right"], 2.0, rng)],
                                  ss.StereoSurfaceOptions(roi=roi))
    u, v = surf.pixels[:, 0], surf.pixels[:, 1]
    assert u.min() >= 200 and u.max() < 400 and v.min() >= 150 and v.max() < 300
    assert surf.valid_fraction >= 0.7 and surf.roi == roi              # measured 0.81 (the ROI holds the occluded band)


# --------------------------------------------------------------------------- files and command line
def write_inputs(folder, left, right, T_left_right, lefts, rights):
    folder = Path(folder)
    for side, imgs in (("left", lefts), ("right", rights)):
        (folder / side).mkdir(parents=True, exist_ok=True)
        for i, img in enumerate(imgs):
            cv2.imwrite(str(folder / side / f"{i:06d}.png"), img)
    write_camera_yaml(folder / "left.yaml", left)
    write_camera_yaml(folder / "right.yaml", right)
    write_stereo_yaml(folder / "stereo.yaml", stereo_doc(left, right, T_left_right))
    return folder


def cli(folder, left="left", right="right", *extra, out="cloud.ply"):
    f = Path(folder)
    return main(["register", "stereo-surface", str(f / left), str(f / right), "--stereo", str(f / "stereo.yaml"),
                 "--camera-left", str(f / "left.yaml"), "--camera-right", str(f / "right.yaml"), "--no-progress",
                 "-o", str(f / out), *extra])


@pytest.fixture(scope="module")
def sample_session():
    from pipelines.samples import rig_session
    return Path(rig_session.ensure_sample_session(progress=False))


def test_command_on_the_sample_session_surface(sample_session, tmp_path, capsys):
    ses = sample_session
    gt = yaml.safe_load((ses / "ground_truth.yaml").read_text())
    left, right = read_camera_yaml(ses / "ground_truth" / "left.yaml"), read_camera_yaml(ses / "ground_truth" / "right.yaml")
    write_stereo_yaml(tmp_path / "stereo.yaml", stereo_doc(left, right, np.array(gt["T_left_right"])))
    for n, cam in (("left", left), ("right", right)):
        write_camera_yaml(tmp_path / f"{n}.yaml", cam)
    sf = ses / "surface"
    args = ["--stereo", str(tmp_path / "stereo.yaml"), "--camera-left", str(tmp_path / "left.yaml"),
            "--camera-right", str(tmp_path / "right.yaml"), "--no-progress"]
    assert main(["register", "stereo-surface", str(sf / "frames.csv"), str(sf / "right"), *args,
                 "-o", str(tmp_path / "cloud.ply"), "--depth", str(tmp_path / "depth.npy"),
                 "--preview", str(tmp_path / "preview.png")]) == 0
    out = capsys.readouterr().out
    assert "points kept" in out and "4 frame pair(s)" in out and "depth" in out
    truth = np.load(ses / gt["sequences"]["surface"]["depth_left"])
    mask = cv2.imread(str(ses / gt["sequences"]["surface"]["phantom_mask_left"]), cv2.IMREAD_GRAYSCALE) > 0
    depth = np.load(tmp_path / "depth.npy")
    e, covered = depth_errors_mm(depth, truth, mask)
    # measured: median 0.059 mm, p95 0.27 mm over 96 % of the phantom
    assert np.median(e) <= 0.1 and np.percentile(e, 95) <= 0.4 and covered >= 0.9, (np.median(e), covered)
    cloud = read_cloud(tmp_path / "cloud.ply")
    assert len(cloud) == int((depth > 0).sum()) and cloud.colors is not None
    assert np.all((cloud.confidence >= 0) & (cloud.confidence <= 1))
    np.testing.assert_allclose(np.sort(cloud.points[:, 2]), np.sort(depth[depth > 0]), atol=1e-6)
    prev = cv2.imread(str(tmp_path / "preview.png"))
    assert prev.shape == (H, W, 3)
    # the folder form of LEFT gives the same cloud; NPY holds x y z confidence
    assert main(["register", "stereo-surface", str(sf / "left"), str(sf / "right"), *args,
                 "-o", str(tmp_path / "cloud.npy")]) == 0
    npy = np.load(tmp_path / "cloud.npy")
    assert npy.shape == (len(cloud), 4)
    np.testing.assert_allclose(npy[:, :3], cloud.points, atol=1e-12)


@pytest.fixture
def inputs(view, tmp_path):
    v = view["view"]
    return write_inputs(tmp_path, v.cameras["left"], v.cameras["right"], v.T_left_right, v.left[:1], v.right[:1])


def test_command_one_pair_and_roi(inputs, capsys):
    assert cli(inputs, "left/000000.png", "right/000000.png", "--roi", "200", "150", "420", "330",
               "--min-depth-mm", "200", "--max-depth-mm", "300") == 0
    out = capsys.readouterr().out
    assert "1 frame pair(s)" in out and "39600 pixels" in out
    cloud = read_cloud(inputs / "cloud.ply")
    assert 0.9 * 220 * 180 <= len(cloud) <= 220 * 180


def _expect_error(capsys, rc, *words):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("ambfpp: error:") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def test_bad_image_inputs_are_refused(inputs, capsys):
    img = cv2.imread(str(inputs / "right" / "000000.png"))
    cv2.imwrite(str(inputs / "small.png"), cv2.resize(img, (320, 240)))
    _expect_error(capsys, cli(inputs, "left/000000.png", "small.png"), "small.png", "320×240", "640×480")
    (inputs / "broken.png").write_bytes(b"not a PNG at all")
    _expect_error(capsys, cli(inputs, "broken.png", "right/000000.png"), "broken.png", "not a readable image")
    (inputs / "empty").mkdir()
    _expect_error(capsys, cli(inputs, "empty", "right"), "empty", "no image files")
    _expect_error(capsys, cli(inputs, "missing.png", "right"), "missing.png")
    (inputs / "notes.txt").write_text("x")
    _expect_error(capsys, cli(inputs, "notes.txt", "right"), "notes.txt", "frames CSV")
    (inputs / "two").mkdir()
    for i in range(2):
        cv2.imwrite(str(inputs / "two" / f"{i}.png"), img)
    _expect_error(capsys, cli(inputs, "left", "two"), "1 left image(s)", "2 right image(s)")
    write_frames_csv(inputs / "frames.csv", ["left/nope.png"], [1.0])
    _expect_error(capsys, cli(inputs, "frames.csv", "right"), "nope.png", "no such image file")
    assert not (inputs / "cloud.ply").exists()


def test_bad_options_and_calibrations_are_refused(inputs, capsys):
    _expect_error(capsys, cli(inputs, "left", "right", "--roi", "600", "0", "700", "100"), "ROI", "640×480")
    _expect_error(capsys, cli(inputs, "left", "right", "--roi", "10", "10", "10", "20"), "ROI")
    _expect_error(capsys, cli(inputs, "left", "right", "--min-depth-mm", "200"), "--max-depth-mm")
    _expect_error(capsys, cli(inputs, "left", "right", "--min-depth-mm", "300", "--max-depth-mm", "200"), "below")
    _expect_error(capsys, cli(inputs, "left", "right", "--block-size", "6"), "block_size", "odd")
    _expect_error(capsys, cli(inputs, "left", "right", out="cloud.txt"), "cloud.txt", ".ply")
    _expect_error(capsys, cli(inputs, "left", "right", "--depth", str(inputs / "depth.png")), "depth.png", ".npy")
    small = read_camera_yaml(inputs / "left.yaml")
    small.width, small.height = 320, 240
    write_camera_yaml(inputs / "left.yaml", small)
    _expect_error(capsys, cli(inputs), "320×240", "stereo calibration")
    assert not (inputs / "cloud.ply").exists()


def test_no_valid_disparity_is_an_error_not_an_empty_file(inputs, capsys):
    flat = np.full((H, W, 3), 128, np.uint8)
    (inputs / "flat_l").mkdir()
    (inputs / "flat_r").mkdir()
    cv2.imwrite(str(inputs / "flat_l" / "0.png"), flat)
    cv2.imwrite(str(inputs / "flat_r" / "0.png"), flat)
    _expect_error(capsys, cli(inputs, "flat_l", "flat_r"), "no disparity", "--min-depth-mm")
    _expect_error(capsys, cli(inputs, "flat_l", "flat_r", "--min-depth-mm", "200", "--max-depth-mm", "300"),
                  "no valid disparity")
    assert not (inputs / "cloud.ply").exists()


def test_algorithm_checks_its_inputs(view):
    rect, v = view["rect"], view["view"]
    with pytest.raises(CameraError, match="2 left and 1 right"):
        ss.reconstruct_surface(rect, v.left[:2], v.right[:1])
    with pytest.raises(CameraError, match="no stereo frames"):
        ss.reconstruct_surface(rect, [], [])
    with pytest.raises(CameraError, match="320×240"):
        ss.reconstruct_surface(rect, [v.left[0][:240, :320]], [v.right[0]])
    with pytest.raises(CameraError, match="both"):
        ss.StereoSurfaceOptions(min_depth_m=0.2)
    with pytest.raises(CameraError, match="mode"):
        ss.StereoSurfaceOptions(mode="fast")
    doc = stereo_doc(v.cameras["left"], v.cameras["right"], v.T_left_right)
    doc["P2"] = doc["P1"].copy()
    with pytest.raises(CameraError, match="horizontal"):
        ss.rectification_from_calibration(doc, v.cameras["left"], v.cameras["right"])


def test_the_stereo_document_of_known_cameras(tmp_path):
    """stereo_doc_from_cameras: F satisfies the epipolar constraint on the true projections of points
    (pixels, 1e-9 of the image scale), the rectification is cv2.stereoRectify's, and the document goes
    through write/read_stereo_yaml."""
    from pipelines.camera.calibrate import stereo_doc_from_cameras
    from pipelines.io import read_stereo_yaml
    left, right = (CameraModel(c.K, np.zeros(5), W, H, name=n) for c, n in ((sc.LEFT, "left"), (sc.RIGHT, "right")))
    T_rl = g.invert_transform(sc.T_LEFT_RIGHT)
    doc = stereo_doc_from_cameras(left, right, T_rl)
    X = np.random.default_rng(2).uniform([-0.02, -0.02, 0.2], [0.02, 0.02, 0.3], (50, 3))
    xl = X @ left.K.T
    xr = (g.transform_points(T_rl, X) @ right.K.T)
    xl, xr = xl / xl[:, 2:], xr / xr[:, 2:]
    assert np.abs(np.einsum("ni,ij,nj->n", xr, doc["F"], xl)).max() < 1e-9 * np.abs(doc["F"]).max() * W * W
    R1 = cv2.stereoRectify(left.K, left.dist, right.K, right.dist, (W, H), T_rl[:3, :3], T_rl[:3, 3].reshape(3, 1),
                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)[0]
    assert np.allclose(doc["R1"], R1) and doc["baseline_m"] == pytest.approx(np.linalg.norm(T_rl[:3, 3]))
    back = read_stereo_yaml(write_stereo_yaml(tmp_path / "stereo.yaml", doc))
    assert np.allclose(np.asarray(back["T_right_left"]), T_rl) and np.allclose(np.asarray(back["P2"]), doc["P2"])
