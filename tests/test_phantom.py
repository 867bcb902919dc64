"""Phantom registration: tracked surface points → mesh (pipelines.registration.phantom).

The synthetic phantom is a rounded box (superellipsoid, exponent 4, half sizes 80 × 60 × 45
mm) with five Gaussian bumps at unsymmetric places, built from open3d's sphere primitive
(39 600 triangles). Its rounded-box body is nearly symmetric under 180° turns, so the bumps
alone make the pose unique: a fair test of the global start.
"""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import open3d as o3d  # noqa: E402

from pipelines import geometry  # noqa: E402
from pipelines.errors import FileFormatError, RegistrationError  # noqa: E402
from pipelines.io import PointPairs, read_transform_yaml, write_transform_yaml  # noqa: E402
from pipelines.io import write_point_pairs  # noqa: E402
from pipelines.registration.phantom import (load_mesh, prepare_phantom,  # noqa: E402
                                            register_phantom, register_phantom_files, sample_surface, so3_starts,
                                            tip_points_from_poses)

SIGMA = 1e-4  # digitisation noise, isotropic, per axis (m)
N_POINTS = 280
HALF_SIZE = np.array([0.080, 0.060, 0.045])
BUMPS = [  # direction, height (m), angular width (rad)
    ((0.6, 0.3, 0.74), 0.012, 0.30), ((-0.5, 0.7, 0.5), 0.009, 0.25), ((0.1, -0.8, 0.6), 0.007, 0.20),
    ((-0.7, -0.4, 0.3), 0.010, 0.35), ((0.9, -0.3, 0.1), 0.006, 0.15)]
T_TRUE = geometry.make_transform(geometry.so3_exp([0.3, -1.2, 2.0]), [0.35, -0.12, 1.4])


def make_phantom_mesh(resolution=100, exponent=4.0):
    """Rounded box with bumps: each vertex of a unit sphere moved to radius ρ(d) along its
    direction d, ρ = (Σ|dₖ/aₖ|^p)^(-1/p) + Σ hⱼ exp(−(∠(d, cⱼ)/wⱼ)²)."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    d = np.asarray(mesh.vertices)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    rho = np.sum(np.abs(d / HALF_SIZE) ** exponent, axis=1) ** (-1.0 / exponent)
    for c, h, w in BUMPS:
        c = np.asarray(c) / np.linalg.norm(c)
        rho += h * np.exp(-(np.arccos(np.clip(d @ c, -1, 1)) / w) ** 2)
    mesh.vertices = o3d.utility.Vector3dVector(d * rho[:, None])
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    return mesh


@pytest.fixture(scope="module")
def mesh():
    return make_phantom_mesh()


@pytest.fixture(scope="module")
def model(mesh):
    return prepare_phantom(mesh)


def digitise(mesh, seed, n=N_POINTS, sigma=SIGMA, z_min=-0.01, offset=0.0):
    """Points on the part of the surface a pointer reaches (z > z_min, ≈ 60 % of the area),
    ``offset`` outside along the normal, in the tracker frame, with isotropic noise;
    returns (tracker points, mesh points, mesh normals)."""
    rng = np.random.default_rng(seed)
    s = sample_surface(mesh, 20 * n, seed=seed)
    pick = rng.choice(np.flatnonzero(s.points[:, 2] > z_min), n, replace=False)
    p_mesh = s.points[pick] + offset * s.normals[pick]
    return geometry.transform_points(T_TRUE, p_mesh) + rng.normal(0, sigma, (n, 3)), p_mesh, s.normals[pick]


@pytest.fixture(scope="module")
def points(mesh):
    return digitise(mesh, seed=7)[0]


def assert_pose(T, tol_m=1e-4, tol_deg=0.1):
    dt, dr = geometry.pose_error(T, T_TRUE)
    assert dt < tol_m and np.rad2deg(dr) < tol_deg, f"pose error {dt * 1e3:.4f} mm, {np.rad2deg(dr):.4f}°"


# --------------------------------------------------------------------------- building blocks
def test_sample_surface_is_uniform_by_area_and_on_the_surface():
    box = o3d.geometry.TriangleMesh.create_box(0.10, 0.05, 0.02)
    n = 20000
    s = sample_surface(box, n, seed=3)
    P = s.points
    on_x = np.isclose(P[:, 0], 0) | np.isclose(P[:, 0], 0.10)
    on_y = np.isclose(P[:, 1], 0) | np.isclose(P[:, 1], 0.05)
    on_z = np.isclose(P[:, 2], 0) | np.isclose(P[:, 2], 0.02)
    assert np.all(on_x | on_y | on_z)  # every point on a face
    assert np.all((P >= -1e-12) & (P <= [0.10 + 1e-12, 0.05 + 1e-12, 0.02 + 1e-12]))
    areas = np.array([0.05 * 0.02, 0.10 * 0.02, 0.10 * 0.05]) * 2
    expected = areas / areas.sum()
    got = np.array([on_x.mean(), on_y.mean(), on_z.mean()])
    assert np.all(np.abs(got - expected) < 4 * np.sqrt(expected * (1 - expected) / n))
    # normals are unit and perpendicular to the face each point lies on
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1)
    assert np.allclose(np.abs(s.normals[on_z & ~on_x & ~on_y]), [0, 0, 1])
    assert np.array_equal(sample_surface(box, 50, seed=3).points, sample_surface(box, 50, seed=3).points)


def test_so3_starts_are_rotations_and_cover_better_than_random():
    S = so3_starts(64)
    geometry.check_rotation(S, tol=1e-12)
    probes = Rotation.random(2000, random_state=1).as_matrix()

    def covering_angle(rotations):
        return geometry.rotation_angle(np.einsum("mji,njk->mnik", probes, rotations)).min(axis=1).max()

    spiral, iid = covering_angle(S), covering_angle(Rotation.random(64, random_state=2).as_matrix())
    assert spiral < iid
    assert np.rad2deg(spiral) < 60  # every probe within 60° of a start


def test_tip_points_from_poses_give_the_pivot_point():
    rng = np.random.default_rng(4)
    tip_tool = np.array([0.012, -0.004, 0.155])
    pivot = np.array([0.1, 0.2, 1.3])
    R = Rotation.random(30, random_state=4).as_matrix()
    T = geometry.make_transform(R, pivot - R @ tip_tool)  # a tool pivoting about its tip
    assert np.allclose(tip_points_from_poses(T, tip_tool), pivot, atol=1e-12)
    one = geometry.make_transform(R[0], rng.normal(size=3))
    assert tip_points_from_poses(one, tip_tool).shape == (1, 3)
    assert np.allclose(tip_points_from_poses(one, tip_tool)[0], R[0] @ tip_tool + one[:3, 3])
    with pytest.raises(RegistrationError, match="tip_tool"):
        tip_points_from_poses(T, [0.0, np.nan, 0.1])


# --------------------------------------------------------------------------- files
def test_load_mesh_converts_a_millimetre_stl_to_metres(mesh, tmp_path):
    in_mm = o3d.geometry.TriangleMesh(mesh)
    in_mm.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * 1e3)
    in_mm.compute_triangle_normals()
    path = tmp_path / "phantom_mm.stl"
    assert o3d.io.write_triangle_mesh(str(path), in_mm)
    loaded = load_mesh(path, units="mm")
    V0, V = np.asarray(mesh.vertices), np.asarray(loaded.vertices)
    assert len(loaded.triangles) == len(mesh.triangles)
    assert np.allclose(V.min(axis=0), V0.min(axis=0), atol=1e-8)  # STL stores float32 millimetres
    assert np.allclose(V.max(axis=0), V0.max(axis=0), atol=1e-8)
    assert abs(loaded.get_surface_area() - mesh.get_surface_area()) < 1e-6 * mesh.get_surface_area()
    assert loaded.has_vertex_normals() and loaded.has_triangle_normals()
    in_m = load_mesh(path, units="m")  # the same file read as metres is 1000 times larger
    assert np.allclose(np.asarray(in_m.get_axis_aligned_bounding_box().get_extent()),
                       1e3 * np.asarray(loaded.get_axis_aligned_bounding_box().get_extent()))


def test_load_mesh_errors_name_the_file(tmp_path):
    cases = {}
    cases["missing.stl"] = "no such"
    (tmp_path / "empty.stl").write_bytes(b"")
    cases["empty.stl"] = "empty"
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((20, 3))))
    assert o3d.io.write_point_cloud(str(tmp_path / "cloud.ply"), cloud)
    cases["cloud.ply"] = "no triangles"
    (tmp_path / "mesh.xyz").write_text("0 0 0\n")
    cases["mesh.xyz"] = "unknown mesh type"
    for name, what in cases.items():
        with pytest.raises(FileFormatError, match=what) as e:
            load_mesh(tmp_path / name)
        assert name in str(e.value)
    with pytest.raises(FileFormatError, match="units"):
        load_mesh(tmp_path / "cloud.ply", units="cm")


def test_icp_recovers_the_pose_from_perturbed_starts(model, points):
    """Acceptance: from 50 starts within 30° (about the phantom centre) and ±20 mm per axis of
    the truth, ≥ 95 % end within 0.1 mm / 0.1° (measured: 50 of 50)."""
    rng = np.random.default_rng(11)
    ok = 0
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        kick = geometry.make_transform(geometry.so3_exp(axis * np.deg2rad(rng.uniform(0, 30))),
                                       rng.uniform(-0.02, 0.02, 3))
        res = register_phantom(points, model, T_init=T_TRUE @ kick)
        dt, dr = geometry.pose_error(res.T_tracker_phantom, T_TRUE)
        ok += dt < 1e-4 and np.rad2deg(dr) < 0.1
        assert res.start == "initial" and res.n_starts == 1 and res.n_agree == 1
    assert ok >= 48, f"{ok} of 50 starts recovered the pose"


def test_result_does_not_depend_on_the_target_sample_density(mesh, points):
    """The last steps fit the exact triangles, so a sparse or dense ICP target gives one pose
    (fitting the sample alone, they differ by about 0.01° here)."""
    sparse, dense = (register_phantom(points, prepare_phantom(mesh, n_target=n, seed=n), T_init=T_TRUE)
                     for n in (3000, 30000))
    dt, dr = geometry.pose_error(sparse.T_tracker_phantom, dense.T_tracker_phantom)
    assert dt < 2e-7 and np.rad2deg(dr) < 5e-4


def test_global_start_finds_the_pose(model, points):
    res = register_phantom(points, model)
    assert_pose(res.T_tracker_phantom)
    assert res.start == "global" and res.n_starts == 64
    assert 3 <= res.n_agree < 64
    # the other end point (the rounded box turned over) fits clearly worse
    assert res.runner_up_inlier_fraction is not None and res.runner_up_inlier_fraction < 0.9
    assert "WARNING" not in res.summary()
    assert "ambiguous" in dataclasses.replace(res, runner_up_inlier_fraction=0.97).summary()
    assert res.inlier_fraction == 1.0
    # noise along the normal of isotropic noise of σ per axis is σ
    assert abs(res.rms_m - SIGMA) < 0.15 * SIGMA and abs(res.sigma_m - SIGMA) < 0.15 * SIGMA


def test_landmarks_start(model, points):
    rng = np.random.default_rng(5)
    outward = np.array([0.2 * np.asarray(c) / np.linalg.norm(c) for c, _, _ in BUMPS[:4]], dtype=np.float32)
    # four bump tops, as picked on the mesh: the surface points closest to points far out above them
    lm_mesh = model.scene.compute_closest_points(o3d.core.Tensor(outward))["points"].numpy().astype(np.float64)
    lm_tracker = geometry.transform_points(T_TRUE, lm_mesh) + rng.normal(0, 1e-3, lm_mesh.shape)  # 1 mm pointer error
    res = register_phantom(points, model, landmarks=PointPairs(lm_mesh, lm_tracker))
    assert_pose(res.T_tracker_phantom)
    assert res.start == "landmarks" and res.n_starts == 1
    assert 0 < res.landmark_rms_m < 3e-3
    res2 = register_phantom(points, model, landmarks=(lm_mesh, lm_tracker))
    assert np.allclose(res2.T_tracker_phantom, res.T_tracker_phantom)
    with pytest.raises(RegistrationError, match="at least 3"):
        register_phantom(points, model, landmarks=(lm_mesh[:2], lm_tracker[:2]))
    with pytest.raises(RegistrationError, match="not both"):
        register_phantom(points, model, landmarks=(lm_mesh, lm_tracker), T_init=T_TRUE)


def test_mesh_path_and_ball_tip(mesh, tmp_path):
    """Points 1.5 mm outside the surface (a ball tip's centre) register with tip_radius."""
    path = tmp_path / "phantom.ply"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    r = 1.5e-3
    P, _, _ = digitise(mesh, seed=8, offset=r)
    res = register_phantom(P, str(path), T_init=T_TRUE, tip_radius=r)
    assert_pose(res.T_tracker_phantom)
    assert abs(np.mean(res.signed_distances) - r) < 3e-5
    assert abs(np.mean(res.distances) - np.sqrt(2 / np.pi) * SIGMA) < 0.2 * SIGMA  # E|N(0, σ²)| = σ√(2/π)
    plain = register_phantom(P, str(path), T_init=T_TRUE)  # ignoring the tip: the fit is off
    assert plain.rms_m > 5 * res.rms_m


def test_covariance_matches_monte_carlo(mesh, model):
    """Mean squared Mahalanobis distance of the pose error under the predicted covariance is
    χ²₆ on average: 6, with standard error √(12/40) = 0.55 over 40 noise draws."""
    _, p_mesh, _ = digitise(mesh, seed=9, sigma=0.0)
    rng = np.random.default_rng(10)
    m2, sig = [], []
    for _ in range(40):
        P = geometry.transform_points(T_TRUE, p_mesh) + rng.normal(0, SIGMA, p_mesh.shape)
        res = register_phantom(P, model, T_init=T_TRUE)
        delta = geometry.pose_delta(res.T_tracker_phantom, T_TRUE)
        m2.append(delta @ np.linalg.solve(res.covariance, delta))
        sig.append(res.sigma_m)
    assert 4.0 < np.mean(m2) < 8.5, f"mean Mahalanobis² {np.mean(m2):.2f}"
    assert abs(np.mean(sig) - SIGMA) < 0.05 * SIGMA
    assert np.allclose(res.covariance, res.covariance.T) and np.all(np.linalg.eigvalsh(res.covariance) > 0)


# --------------------------------------------------------------------------- bad input
def test_degenerate_input_raises_clearly(model, points):
    with pytest.raises(RegistrationError, match="at least 6"):
        register_phantom(points[:2], model)
    bad = points.copy()
    bad[17, 1] = np.nan
    with pytest.raises(RegistrationError, match=r"NaN or infinity in point\(s\) \[17\]"):
        register_phantom(bad, model)
    with pytest.raises(RegistrationError, match=r"\(N, 3\)"):
        register_phantom(points[:, :2], model)
    with pytest.raises(RegistrationError, match="wrong units"):  # millimetres read as metres
        register_phantom(points * 1e3, model)
    rng = np.random.default_rng(12)
    cloud = T_TRUE[:3, 3] + rng.uniform(-0.06, 0.06, (N_POINTS, 3))  # a blob of points, not a surface
    with pytest.raises(RegistrationError, match=r"of 280 points lie within 1.00 mm"):
        register_phantom(cloud, model, T_init=T_TRUE)


def test_points_on_one_flat_face_do_not_fix_the_pose():
    box = o3d.geometry.TriangleMesh.create_box(0.10, 0.08, 0.06)
    rng = np.random.default_rng(13)
    top = np.c_[rng.uniform(0.01, 0.09, 60), rng.uniform(0.01, 0.07, 60), np.full(60, 0.06)]
    with pytest.raises(RegistrationError, match="do not fix the pose"):
        register_phantom(top, box, T_init=np.eye(4))
    # the same box with points on three faces is fine
    side = np.c_[rng.uniform(0.01, 0.09, 60), np.zeros(60), rng.uniform(0.01, 0.05, 60)]
    end = np.c_[np.full(60, 0.10), rng.uniform(0.01, 0.07, 60), rng.uniform(0.01, 0.05, 60)]
    res = register_phantom(np.vstack([top, side, end]), box, T_init=np.eye(4))
    assert np.allclose(res.T_tracker_phantom, np.eye(4), atol=1e-6)


# --------------------------------------------------------------------------- output
def test_transform_yaml_round_trip(model, points, tmp_path):
    res = register_phantom(points, model, T_init=T_TRUE)
    path = write_transform_yaml(tmp_path / "T_tracker_phantom.yaml", res.to_record())
    rec = read_transform_yaml(path)
    assert (rec.parent, rec.child, rec.n_samples) == ("tracker", "phantom", N_POINTS)
    assert rec.method == "phantom-point-to-plane-icp"
    assert np.allclose(rec.matrix, res.T_tracker_phantom, atol=1e-12)
    assert np.allclose(rec.covariance, res.covariance, rtol=1e-12)
    assert rec.residuals["rms_m"] == pytest.approx(res.rms_m)
    assert rec.residuals["inlier_fraction"] == pytest.approx(res.inlier_fraction)
    assert rec.extra["n_starts"] == 1 and rec.extra["n_agree"] == 1 and rec.extra["start"] == "initial"


def test_register_phantom_files_in_millimetres(mesh, points, tmp_path):
    """The CLI's function: points CSV, mesh STL and landmarks CSV all in mm → YAML in metres."""
    in_mm = o3d.geometry.TriangleMesh(mesh)
    in_mm.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * 1e3)
    in_mm.compute_triangle_normals()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "phantom.stl"), in_mm)
    body = "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in (points * 1e3).tolist())
    (tmp_path / "points.csv").write_text("# units: mm\nx,y,z\n" + body)
    lm_mesh = np.array([[0.0, 0.0, 0.05], [0.08, 0.0, 0.0], [0.0, 0.06, 0.0], [-0.08, 0.0, 0.0]])
    write_point_pairs(tmp_path / "landmarks.csv", PointPairs(lm_mesh, geometry.transform_points(T_TRUE, lm_mesh)))
    res = register_phantom_files(tmp_path / "points.csv", tmp_path / "phantom.stl", tmp_path / "landmarks.csv",
                                 mesh_units="mm", out_path=tmp_path / "T_tracker_phantom.yaml")
    assert_pose(res.T_tracker_phantom)
    rec = read_transform_yaml(tmp_path / "T_tracker_phantom.yaml")
    assert np.allclose(rec.matrix, res.T_tracker_phantom, atol=1e-12)
    assert rec.extra["start"] == "landmarks" and (rec.parent, rec.child) == ("tracker", "phantom")
    # points digitised in a reference marker's frame (its "# frame:" comment): that frame is the parent
    (tmp_path / "points.csv").write_text("# frame: phantom_marker\n# units: mm\nx,y,z\n" + body)
    register_phantom_files(tmp_path / "points.csv", tmp_path / "phantom.stl", tmp_path / "landmarks.csv",
                           mesh_units="mm", out_path=tmp_path / "T_ref_phantom.yaml")
    assert read_transform_yaml(tmp_path / "T_ref_phantom.yaml").parent == "phantom_marker"
    line = res.summary()
    assert f"RMS distance {res.rms_m * 1e3:.3f} mm" in line and abs(res.rms_m - SIGMA) < 0.15 * SIGMA
    assert "100.0% of 280 points within 1.00 mm" in line and "1 of 1 starts agreed" in line
    assert "WARNING" not in line
