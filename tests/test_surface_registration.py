"""Surface registration (pipelines.registration.surface): a camera-frame cloud of the sample
session's phantom (meshes/phantom.stl, mm) on a drape, fitted to the mesh.

The clouds are ray-cast (open3d RaycastingScene, :mod:`pipelines.registration.surface_synthetic`)
from a 1800 px, 640×480 camera 250 mm above the phantom's top, tilted a few degrees, with
Gaussian noise along each ray; the drape is a plane 0.3 mm below the phantom's base. The
sample session's own ground-truth depth map is registered too.
"""

import numpy as np
import pytest
import yaml

import open3d as o3d

from pipelines import geometry
from pipelines.cli import main
from pipelines.errors import RegistrationError
from pipelines.io import (PointPairs, TransformRecord, read_camera_yaml, read_cloud, read_length_table,
                          read_transform_yaml, write_cloud, write_point_pairs, write_transform_yaml)
from pipelines.io.mesh import load_mesh
from pipelines.registration.phantom import prepare_phantom
from pipelines.registration.surface import register_surface, register_surface_files, voxel_downsample
from pipelines.registration.surface_synthetic import camera_above, simulate_surface_cloud
from pipelines.samples import rig_session

K = np.array([[1800.0, 0.0, 320.0], [0.0, 1800.0, 240.0], [0.0, 0.0, 1.0]])
T_TRUE = camera_above([0.003, -0.002, 0.022], 0.25, (np.deg2rad(5.0), np.deg2rad(-4.0)), np.deg2rad(37.0))


@pytest.fixture(scope="module")
def session():
    return rig_session.ensure_sample_session()


@pytest.fixture(scope="module")
def mesh_path(session):
    return session / "meshes" / "phantom.stl"


@pytest.fixture(scope="module")
def mesh(mesh_path):
    return load_mesh(mesh_path, units="mm")


@pytest.fixture(scope="module")
def model(mesh):
    return prepare_phantom(mesh)


@pytest.fixture(scope="module")
def cloud(mesh):
    """The full 640×480 cloud, 0.1 mm noise along the rays."""
    return simulate_surface_cloud(mesh, T_TRUE, K, noise_m=1e-4, seed=1)


def pose_error(T, T_ref=T_TRUE):
    dt, dr = geometry.pose_error(T, T_ref)
    return dt * 1e3, np.degrees(dr)


def mahalanobis(res, T_ref=T_TRUE):
    d = geometry.pose_delta(res.T_cam_phantom, T_ref)
    return float(np.sqrt(d @ np.linalg.solve(res.covariance, d)))


def test_voxel_downsample_keeps_one_measured_point_per_voxel():
    rng = np.random.default_rng(3)
    P = rng.uniform(0, 0.01, (5000, 3))
    conf = rng.random(5000)
    idx = voxel_downsample(P, 2e-3, conf)
    cells = np.floor((P - P.min(axis=0)) / 2e-3).astype(int)
    keys = [tuple(c) for c in cells]
    assert len(idx) == len(set(keys)) and np.all(np.diff(idx) > 0)      # one per occupied voxel, sorted
    best = {}
    for i, k in enumerate(keys):
        if k not in best or conf[i] > conf[best[k]]:
            best[k] = i
    assert sorted(best.values()) == idx.tolist()                          # the most confident of each
    idx2 = voxel_downsample(P, 2e-3)                                      # no confidence: nearest the mean
    k = keys[idx2[0]]
    members = [i for i, kk in enumerate(keys) if kk == k]
    mean = P[members].mean(axis=0)
    assert idx2[0] == members[int(np.argmin(np.sum((P[members] - mean) ** 2, axis=1)))]


def test_global_start_finds_the_pose_despite_the_drape(cloud, model):
    assert 0.3 < cloud.on_mesh.mean() < 0.5                             # most of the image is drape
    res = register_surface(cloud.points, model)
    dt, dr = pose_error(res.T_cam_phantom)
    assert dt < 0.02 and dr < 0.02, f"{dt:.4f} mm, {dr:.4f}°"
    assert mahalanobis(res) < 4.0
    assert res.start == "global" and res.n_agree >= 2
    assert res.n_input == len(cloud.points) and 5000 < res.n_points <= 20000
    assert 0.3 < res.inlier_fraction < 0.45 and res.rms_m < 1.2e-4      # the drape trimmed, noise 0.1 mm along rays
    assert res.runner_up_inlier_fraction is None or res.runner_up_inlier_fraction < 0.9 * res.inlier_fraction
    assert "global start" in res.summary() and "WARNING" not in res.summary()


def test_initial_guess_and_landmark_starts(cloud, model, session):
    T0 = geometry.perturb(T_TRUE, [0.003, -0.002, 0.002, 0.03, -0.04, 0.05])   # 4 mm, 4° off
    res = register_surface(cloud.points, model, T_init=T0)
    assert res.start == "initial"
    dt, dr = pose_error(res.T_cam_phantom)
    assert dt < 0.02 and dr < 0.02, f"{dt:.4f} mm, {dr:.4f}°"
    lm, _ = read_length_table(session / "cad" / "phantom_landmarks.csv", ("x", "y", "z"), "name")
    pairs = PointPairs(lm, geometry.transform_points(T_TRUE, lm) + np.random.default_rng(0).normal(0, 5e-4, lm.shape))
    res_lm = register_surface(cloud.points, model, landmarks=pairs)
    assert res_lm.start == "landmarks"
    np.testing.assert_allclose(res_lm.T_cam_phantom, res.T_cam_phantom, atol=1e-9)


def test_small_noisy_cloud(mesh, model):
    """0.3 mm noise, every 4th pixel, at most 2000 points: a worse cloud, still within its σ."""
    c = simulate_surface_cloud(mesh, T_TRUE, K, noise_m=3e-4, seed=2, stride=4)
    res = register_surface(c.points, model, max_points=2000)
    assert res.n_points == 2000
    dt, dr = pose_error(res.T_cam_phantom)
    assert dt < 0.15 and dr < 0.4, f"{dt:.4f} mm, {dr:.4f}°"
    assert mahalanobis(res) < 4.75                                        # χ²₆ at 99.9 %


def test_covariance_matches_monte_carlo(mesh, model):
    """The sandwich covariance against the scatter of 30 noisy clouds (every 3rd pixel, at most
    4000 points, 0.1 mm along the rays): mean squared error about the truth / predicted."""
    deltas, covs = [], []
    for seed in range(30):
        c = simulate_surface_cloud(mesh, T_TRUE, K, noise_m=1e-4, seed=100 + seed, stride=3)
        res = register_surface(c.points, model, T_init=T_TRUE, max_points=4000, seed=seed)
        deltas.append(geometry.pose_delta(res.T_cam_phantom, T_TRUE))
        covs.append(res.covariance)
    d, C = np.array(deltas), np.mean(covs, axis=0)
    mse = d.T @ d / len(d)
    for block, name in ((slice(0, 3), "translation"), (slice(3, 6), "rotation")):
        ratio = np.trace(mse[block, block]) / np.trace(C[block, block])
        assert 0.7 < ratio < 1.3, f"{name}: Monte-Carlo / predicted = {ratio:.2f}"


def test_sample_session_ground_truth_depth(session, model):
    """The sample's noise-free depth map, back-projected through the true (distorted) left
    camera: T_left_phantom within 0.05 mm and 0.02° of the truth."""
    truth = yaml.safe_load((session / "ground_truth.yaml").read_text())
    T_left_phantom = np.array(truth["sequences"]["surface"]["T_left_phantom"])
    z = np.load(session / "ground_truth" / "surface_depth_left.npy")
    cam = read_camera_yaml(session / "ground_truth" / "left.yaml")
    import cv2
    v, u = np.nonzero(z > 0)
    xy = cv2.undistortPoints(np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    P = np.column_stack([xy * z[v, u, None], z[v, u]])
    res = register_surface(P, model)
    dt, dr = pose_error(res.T_cam_phantom, T_left_phantom)
    assert dt < 0.05 and dr < 0.02, f"{dt:.4f} mm, {dr:.4f}°"


def test_degenerate_clouds_raise_clearly(cloud, model):
    P = cloud.points
    rng = np.random.default_rng(4)
    plane = np.column_stack([rng.uniform(-0.03, 0.03, (3000, 2)), 0.25 + rng.normal(0, 1e-4, 3000)])
    line = np.column_stack([rng.uniform(-0.03, 0.03, 3000), rng.normal(0, 1e-4, (3000, 2)) + [0, 0.25]])
    blob = rng.normal(0, 0.01, (3000, 3)) + [0.0, 0.0, 0.25]                   # no phantom in it
    cases = [
        (np.zeros((0, 3)), {}, "empty"),
        (np.full((50, 3), np.nan), {}, "empty: all 50 points have NaN"),
        (P[:20], {}, r"only 4 points after 1 mm voxel downsampling \(20 given\)"),
        (P[:, :2], {}, r"shape \(307200, 2\)"),
        (plane, {}, "flat.*a plane fixes only 3 of 6 degrees of freedom"),
        (line, {}, "a line"),
        (P * 1000, {}, "wrong units.*1000×|wrong units"),
        (P / 1000, {}, "wrong units"),
        (P, {"T_init": geometry.perturb(T_TRUE, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0])},     # 100 mm off: no overlap
         r"only 0\.0% of the 11550 cloud points .*initial start \(RMS distance of all points \d+\.\d+ mm"),
        (blob, {}, r"only \d+\.\d% of the \d+ cloud points lie within 1.00 mm"),
    ]
    for points, kw, message in cases:
        with pytest.raises(RegistrationError, match=message):
            register_surface(points, model, **kw)
    with pytest.raises(RegistrationError, match="min_overlap"):
        register_surface(P, model, min_overlap=0.0)


def test_files_and_cli(cloud, mesh_path, model, tmp_path, capsys):
    ply = write_cloud(tmp_path / "cloud.ply", cloud.points[::3])
    out = tmp_path / "T_left_phantom.yaml"
    assert main(["register", "surface", str(ply), str(mesh_path), "--mesh-units", "mm", "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert "surface registration (global start)" in line and "wrote" in line
    rec = read_transform_yaml(out)
    assert (rec.parent, rec.child, rec.transform_type) == ("left", "phantom", "rigid") and rec.covariance is not None
    dt, dr = pose_error(rec.matrix)
    assert dt < 0.03 and dr < 0.03
    # the same cloud written by another tool (open3d, binary PCD in mm) and a start from --init
    pcd = tmp_path / "other.pcd"
    o3d.io.write_point_cloud(str(pcd), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points[::3] * 1e3)))
    init = write_transform_yaml(tmp_path / "init.yaml", TransformRecord(
        geometry.perturb(T_TRUE, [0.002, 0, 0, 0, 0.02, 0]), "left", "phantom"))
    out2 = tmp_path / "T2.yaml"
    assert main(["register", "surface", str(pcd), str(mesh_path), "--mesh-units", "mm", "--cloud-units", "mm",
                 "--init", str(init), "--voxel-mm", "1.5", "--parent", "cam", "-o", str(out2)]) == 0
    assert "initial start" in capsys.readouterr().out
    rec2 = read_transform_yaml(out2)
    assert rec2.parent == "cam" and rec2.extra["voxel_m"] == pytest.approx(1.5e-3)
    dt, dr = pose_error(rec2.matrix)
    assert dt < 0.05 and dr < 0.06
    # landmarks from a CSV
    lm = np.array([[0.0, 0.0, 0.021], [0.02, 0.01, 0.022], [-0.02, 0.01, 0.021], [0.0, -0.015, 0.0205]])
    write_point_pairs(tmp_path / "pairs.csv", PointPairs(lm, geometry.transform_points(T_TRUE, lm)))
    res = register_surface_files(ply, mesh_path, None, mesh_units="mm", landmarks_path=tmp_path / "pairs.csv")
    assert res.start == "landmarks" and pose_error(res.T_cam_phantom)[0] < 0.03
    # bad input: one line, exit 2
    flat = write_cloud(tmp_path / "flat.npy", np.column_stack([np.random.default_rng(1).uniform(-0.03, 0.03, (900, 2)),
                                                               np.full(900, 0.25)]))
    assert main(["register", "surface", str(flat), str(mesh_path), "--mesh-units", "mm", "-o",
                 str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "flat.npy" in err and "a plane fixes only 3 of 6" in err
    assert not (tmp_path / "x.yaml").exists()
    with pytest.raises(SystemExit):                              # --init and --landmarks exclude each other
        main(["register", "surface", str(ply), str(mesh_path), "--init", str(init), "--landmarks",
              str(tmp_path / "pairs.csv"), "-o", str(tmp_path / "y.yaml")])
    assert "not allowed with argument" in capsys.readouterr().err
    assert main(["register", "surface", str(tmp_path / "nope.ply"), str(mesh_path), "-o",
                 str(tmp_path / "z.yaml")]) == 2
    assert "nope.ply" in capsys.readouterr().err
    nan_cloud = write_cloud(tmp_path / "nan.npy", np.full((10, 3), 0.1))
    np.save(nan_cloud, np.full((10, 3), np.nan))
    with pytest.raises(RegistrationError, match=r"nan.npy \(10 rows with NaN left out\).*empty"):
        register_surface_files(nan_cloud, mesh_path, None, mesh_units="mm")
    assert len(read_cloud(nan_cloud)) == 0
