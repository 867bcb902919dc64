"""Synthetic camera-frame surface clouds of a mesh, for tests and benchmarks of
:func:`pipelines.registration.surface.register_surface`: what a stereo camera (or a depth
network) sees of a phantom lying on a drape.

:func:`simulate_surface_cloud` casts one ray per pixel of a pinhole camera (open3d
``RaycastingScene``) at the mesh and at a drape plane just below the mesh's base, and adds
Gaussian noise along each ray (a stereo camera's error is mostly depth). Metres throughout.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import RegistrationError


@dataclass
class SimulatedCloud:
    """``points`` (N, 3) in the camera frame (m), ``on_mesh`` (N,) bool (the ray hit the mesh,
    not the drape), ``T_cam_mesh`` the true pose (4×4), ``noise_m`` the σ along the rays."""

    points: np.ndarray
    on_mesh: np.ndarray
    T_cam_mesh: np.ndarray
    noise_m: float


def camera_above(target_mesh, distance_m, tilt_rad=(0.0, 0.0), roll_rad=0.0):
    """T_cam_mesh (4×4) of a camera (OpenCV axes: z forward, y down) looking straight down the
    mesh's −z at ``target_mesh`` (3,) m from ``distance_m``, then tilted about its x and y by
    ``tilt_rad`` and rolled about its axis by ``roll_rad``; the target stays on the optical axis."""
    R_mesh_cam = np.diag([1.0, -1.0, -1.0]) @ geometry.so3_exp([tilt_rad[0], 0, 0]) \
        @ geometry.so3_exp([0, tilt_rad[1], 0]) @ geometry.so3_exp([0, 0, roll_rad])
    t = np.asarray(target_mesh, dtype=np.float64) - distance_m * R_mesh_cam[:, 2]
    return geometry.invert_transform(geometry.make_transform(R_mesh_cam, t))


def simulate_surface_cloud(mesh, T_cam_mesh, K, image_size=(640, 480), noise_m=1e-4, seed=0, drape_offset_m=3e-4,
                           drape_half_m=0.25, stride=1, drape=True) -> SimulatedCloud:
    """Ray-cast a camera-frame cloud of ``mesh`` (open3d legacy TriangleMesh, m) on a drape.

    T_cam_mesh: 4×4 (p_cam = T p_mesh); K: 3×3 pinhole intrinsics (px); image_size: (width,
    height) px; every ``stride``-th pixel in both directions casts a ray through its centre.
    The drape is the plane z = −drape_offset_m of the mesh frame (a square of half size
    drape_half_m), unless ``drape`` is False. Hits get N(0, noise_m²) added along the ray
    (numpy default_rng(seed)). Returns a :class:`SimulatedCloud`.
    """
    import open3d as o3d

    T_cam_mesh = geometry.check_transform(T_cam_mesh, name="T_cam_mesh")
    scene = o3d.t.geometry.RaycastingScene()
    mesh_id = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    if drape:
        h, z = drape_half_m, -drape_offset_m
        V = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], dtype=np.float32)
        scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)))
    w, hgt = image_size
    u, v = np.meshgrid(np.arange(0, w, stride) + 0.5, np.arange(0, hgt, stride) + 0.5)
    d_cam = np.linalg.solve(np.asarray(K, dtype=np.float64), np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    d_cam = (d_cam / np.linalg.norm(d_cam, axis=0)).T
    T_mesh_cam = geometry.invert_transform(T_cam_mesh)
    origin = np.broadcast_to(T_mesh_cam[:3, 3], d_cam.shape)
    rays = np.hstack([origin, d_cam @ T_mesh_cam[:3, :3].T]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    ok = np.isfinite(t_hit)
    if not ok.any():
        raise RegistrationError("simulate_surface_cloud: no ray hits the mesh or the drape")
    rng = np.random.default_rng(seed)
    depth = t_hit[ok] + rng.normal(0.0, noise_m, int(ok.sum()))
    points = d_cam[ok] * depth[:, None]
    on_mesh = hit["geometry_ids"].numpy()[ok] == mesh_id
    return SimulatedCloud(points, on_mesh, T_cam_mesh, float(noise_m))
