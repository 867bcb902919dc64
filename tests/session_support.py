"""A small synthetic session on disk for renderer and packager tests: a drill (cylinder with a
cone tip) partly in front of a phantom (box), seen by one camera with a non-centred
principal point, fx ≠ fy and mild distortion; frames are textured noise images."""

from pathlib import Path

import cv2
import numpy as np
import yaml

from pipelines import geometry as g
from pipelines.io import CameraModel, write_camera_yaml, write_tum

K = np.array([[820.0, 0.0, 301.3], [0.0, 790.0, 257.8], [0.0, 0.0, 1.0]])
DIST = np.array([-0.05, 0.01, 0.0003, -0.0002, 0.0])
SIZE = (640, 480)
TIP_MM = 115.0


def drill_mesh_mm():
    import open3d as o3d
    body = o3d.geometry.TriangleMesh.create_cylinder(radius=6.0, height=100.0, resolution=48)
    body.translate((0, 0, 50.0))
    tip = o3d.geometry.TriangleMesh.create_cone(radius=6.0, height=15.0, resolution=48)
    tip.translate((0, 0, 100.0))
    mesh = body + tip
    mesh.compute_triangle_normals()
    return mesh


def phantom_mesh_mm():
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh.create_box(80.0, 60.0, 40.0)
    mesh.translate((-40.0, -30.0, -20.0))
    mesh.compute_triangle_normals()
    return mesh


def poses(n):
    """T_cam_phantom (n, 4, 4) fixed, T_cam_drill (n, 4, 4) sweeping across it."""
    T_ph = g.make_transform(g.so3_exp([0.4, -0.3, 0.2]), [0.0, 0.01, 0.45])
    out = []
    for k in range(n):
        u = k / max(n - 1, 1)
        R = g.so3_exp([1.9, 0.2 + 0.3 * u, -0.4])
        out.append(g.make_transform(R, [-0.06 + 0.12 * u, -0.02, 0.36]))
    return np.repeat(T_ph[None], n, 0), np.array(out)


def make_toy_session(root, n_frames=5, seed=0):
    """Write the session under ``root``; returns (session.yaml path, dict of ground truth)."""
    import open3d as o3d
    root = Path(root)
    for d in ("meshes", "calib", "left", "poses"):
        (root / d).mkdir(parents=True, exist_ok=True)
    assert o3d.io.write_triangle_mesh(str(root / "meshes" / "drill.stl"), drill_mesh_mm())
    assert o3d.io.write_triangle_mesh(str(root / "meshes" / "phantom.ply"), phantom_mesh_mm())
    write_camera_yaml(root / "calib" / "left.yaml", CameraModel(K, DIST, *SIZE, name="left"))
    rng = np.random.default_rng(seed)
    times = 1000.0 + np.arange(n_frames) / 30.0
    rows = ["file,frame_time"]
    for i, t in enumerate(times):
        img = cv2.GaussianBlur(rng.integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8), (0, 0), 2)
        cv2.imwrite(str(root / "left" / f"f{i:03d}.png"), img)
        rows.append(f"f{i:03d}.png,{float(t)!r}")
    (root / "left" / "frames.csv").write_text("\n".join(rows) + "\n")
    T_ph, T_dr = poses(n_frames)
    write_tum(root / "poses" / "left_phantom.tum", times, T_ph)
    keep = np.arange(n_frames) != n_frames - 1          # the drill is not tracked in the last frame
    write_tum(root / "poses" / "left_drill.tum", times[keep], T_dr[keep])
    doc = {"name": "toy", "cameras": {"left": {"camera": "calib/left.yaml", "frames": "left/frames.csv"}},
           "objects": {"drill": {"mesh": "meshes/drill.stl", "units": "mm", "id": 1,
                                 "keypoints": {"tip": [0.0, 0.0, TIP_MM / 1e3]}},
                       "phantom": {"mesh": "meshes/phantom.ply", "units": "mm", "id": 2}},
           "poses": {"left": {"drill": "poses/left_drill.tum", "phantom": "poses/left_phantom.tum"}}}
    (root / "session.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root / "session.yaml", {"times": times, "T_cam_phantom": T_ph, "T_cam_drill": T_dr, "drill_tracked": keep}
