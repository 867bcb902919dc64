"""The calibration subcommands as a user runs them (installed ``ambfpp`` in a subprocess)."""

import numpy as np
import yaml

from pipelines import geometry
from pipelines.calibration.pivot import pivot_calibration, read_pivot_poses
from pipelines.io import PointPairs, TransformRecord, read_transform_yaml, write_point_pairs, write_transform_yaml

from test_cli import run


def test_calibrate_pivot_on_real_data(sksurgery_tum, tmp_path):
    tum = sksurgery_tum                                     # stamps from 1 s: see conftest.shifted_tum_copy
    p = run("calibrate", "pivot", tum, "--method", "ransac", "--seed", "0", "-o", tmp_path / "tip.yaml")
    assert "tip offset" in p.stdout and "51 of 57 poses" in p.stdout
    rec = read_transform_yaml(tmp_path / "tip.yaml")
    ref = pivot_calibration(read_pivot_poses(tum).T, "ransac", seed=0)
    assert np.allclose(rec.matrix[:3, 3], ref.tip_offset) and np.allclose(rec.covariance[:3, :3], ref.tip_covariance)
    assert rec.method == "pivot_ransac" and rec.n_samples == 51


def test_calibrate_pivot_skips_bad_lines_and_refuses_little_rotation(tmp_path):
    rng = np.random.default_rng(0)
    lines = []
    for i in range(30):
        R = geometry.so3_exp(rng.normal(0, 0.01, 3))           # almost no rotation
        t = R @ [0, 0, -0.2] + [0.1, 0.2, 1.5]
        q = geometry.matrix_to_quat(R)
        lines.append(f"{i * 0.01} {t[0]} {t[1]} {t[2]} {q[0]} {q[1]} {q[2]} {q[3]}")
    lines.insert(4, "0.035 1 2 3 0 0 0")                        # a broken line
    (tmp_path / "flat.tum").write_text("\n".join(lines) + "\n")
    p = run("calibrate", "pivot", tmp_path / "flat.tum", "-o", tmp_path / "tip.yaml", ok=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "skipped 1 line" in p.stdout and f"{tmp_path / 'flat.tum'}:5" in p.stdout
    assert "spread" in p.stderr and "15" in p.stderr
    assert not (tmp_path / "tip.yaml").exists()


def test_analyze_chain(tmp_path):
    T = geometry.make_transform(geometry.so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.3])
    write_transform_yaml(tmp_path / "cam_marker.yaml", TransformRecord(
        T, "cam_marker", "cam", covariance=np.diag([1e-8] * 3 + [1e-6] * 3)))
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump({
        "units": "mm", "target_point_mm": [0, 0, 150],
        "links": [{"file": "cam_marker.yaml", "inverse": True},
                  {"name": "tool", "matrix": np.eye(4).tolist(), "sigma_translation_mm": 0.1,
                   "sigma_rotation_deg": 0.05}]}))
    out = tmp_path / "report"
    p = run("analyze", "chain", tmp_path / "chain.yaml", "--out", out)
    assert "cam_marker" in p.stdout and "tool" in p.stdout
    for name in ("chain_report.md", "chain_shares.png", "chain_analysis.json"):
        assert (out / name).stat().st_size > 0
    p = run("analyze", "chain", tmp_path / "missing.yaml", ok=False)
    assert p.returncode == 2 and "missing.yaml" in p.stderr and "Traceback" not in p.stderr


def test_register_phantom(tmp_path):
    import open3d as o3d
    from test_phantom import T_TRUE, digitise, make_phantom_mesh
    mesh = make_phantom_mesh(resolution=60)
    assert o3d.io.write_triangle_mesh(str(tmp_path / "phantom.ply"), mesh)
    pts = digitise(mesh, seed=3)[0]
    (tmp_path / "points.csv").write_text("x,y,z\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in pts.tolist()))
    lm = np.array([[0.0, 0.0, 0.05], [0.08, 0.0, 0.0], [0.0, 0.06, 0.0], [-0.08, 0.0, 0.0]])
    write_point_pairs(tmp_path / "lm.csv", PointPairs(lm, geometry.transform_points(T_TRUE, lm)))
    p = run("register", "phantom", tmp_path / "points.csv", tmp_path / "phantom.ply", "--landmarks",
            tmp_path / "lm.csv", "-o", tmp_path / "T.yaml")
    assert "RMS distance" in p.stdout
    dt, dr = geometry.pose_error(read_transform_yaml(tmp_path / "T.yaml").matrix, T_TRUE)
    assert dt < 1e-4 and np.rad2deg(dr) < 0.1


def test_calibrate_stereo_and_camera_on_real_pairs(shared_data, tmp_path):
    from pipelines.camera.report import read_stereo_yaml
    from pipelines.io import read_camera_yaml
    (tmp_path / "board.yaml").write_text("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 1.0\nunits: m\n"
                                         "subpix_window: 11\n")
    d = shared_data / "stereo_opencv"
    p = run("calibrate", "stereo", d / "left", d / "right", "--board", tmp_path / "board.yaml", "--out", tmp_path / "s",
            "--k-coefficients", "3")
    assert "stereo: 13/13 pairs" in p.stdout
    left = read_camera_yaml(tmp_path / "s" / "left.yaml")
    assert abs(left.K[0, 0] - 536.07) < 0.01 and abs(left.K[1, 2] - 235.54) < 0.01     # plain OpenCV's figures
    stereo = read_stereo_yaml(tmp_path / "s" / "stereo.yaml")
    assert abs(stereo["baseline_m"] - 3.345) < 1e-3
    p = run("calibrate", "camera", d / "left", "--board", tmp_path / "board.yaml", "--reject-k", "2",
            "--name", "left", "--out", tmp_path / "m")
    assert "rejected" in p.stdout and (tmp_path / "m" / "left.yaml").is_file()
    p = run("calibrate", "camera", tmp_path, "--board", tmp_path / "board.yaml", "--out", tmp_path / "x", ok=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "no image files" in p.stderr


def test_calibrate_hand_eye_files(tmp_path):
    from pipelines.calibration.hand_eye_synthetic import synthetic_rig
    from pipelines.io import write_tum
    rig = synthetic_rig(20, np.deg2rad(0.1), 0.3e-3, outlier_fraction=0.1, seed=1, noise_seed=2)
    t = 10.0 + np.arange(20) * 0.5
    write_tum(tmp_path / "hand.tum", t, rig.T_base_hand)
    write_tum(tmp_path / "eye.tum", t + 0.001, rig.T_cam_target)        # stamps 1 ms apart pair
    p = run("calibrate", "hand-eye", tmp_path / "hand.tum", tmp_path / "eye.tum", "-o", tmp_path / "X.yaml")
    assert "20" in p.stdout and "wrote" in p.stdout
    X = read_transform_yaml(tmp_path / "X.yaml")
    dt, dr = geometry.pose_error(X.matrix, rig.X)
    assert dt < 1e-3 and np.rad2deg(dr) < 0.2 and X.covariance is not None
    p = run("calibrate", "hand-eye", tmp_path / "hand.tum", tmp_path / "eye.tum", "--model", "axzb",
            "-o", tmp_path / "X2.yaml", "--z-output", tmp_path / "Z.yaml", "--compare")
    assert (tmp_path / "Z.yaml").is_file() and "| opencv-horaud |" in p.stdout and "residual over all 20 poses" in p.stdout
    p = run("calibrate", "hand-eye", tmp_path / "hand.tum", tmp_path / "eye.tum", "--invert-eye", "-o", tmp_path / "W.yaml")
    assert "wrong way round" in p.stdout and "--invert-eye" in p.stdout
    p = run("calibrate", "hand-eye", tmp_path / "hand.tum", tmp_path / "eye.tum", "--tolerance-s", "0.0001",
            "-o", tmp_path / "X3.yaml", ok=False)
    assert p.returncode == 2 and "no pose pairs" in p.stderr and "Traceback" not in p.stderr
