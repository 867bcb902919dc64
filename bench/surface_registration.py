#!/usr/bin/env python3
"""Surface registration (``register surface``): pose error against point count and noise, and
the time of one registration against one open3d point-to-plane ICP run on the same cloud.

The clouds are the sample session's phantom (meshes/phantom.stl) ray-cast from a 1800 px,
640×480 camera 250 mm above its top, tilted 5° and 4° and rolled 37°, on a drape 0.3 mm below
its base (:mod:`pipelines.registration.surface_synthetic`), with Gaussian noise σ along each
ray; 1 mm voxels, then at most N points (``max_points``). Prints Markdown:

1. per σ and N: median translation (mm) and rotation (°) error over the seeds of
   ``register_surface`` started 2 mm / 2° off the truth, the median predicted σ (RSS of the
   covariance's translation and rotation blocks), and the median error of open3d's
   ``registration_icp`` (point-to-plane, 2 mm correspondences, no trimming: the drape is in it)
   from the same start on the same N points against the same mesh sample;
2. per N (σ = 0.1 mm): median time of ``register_surface`` with the multi-start search (no
   start given) and from the start, and of the one open3d ICP run, all on the same N points,
   with the ratios; measured in the same run, taking turns; then the time of downsampling the
   whole 640×480 cloud.
"""

import argparse
import os
import platform
import time

import numpy as np

from pipelines import geometry
from pipelines.io.mesh import load_mesh
from pipelines.registration.phantom import prepare_phantom
from pipelines.registration.surface import downsample_cloud, register_surface
from pipelines.registration.surface_synthetic import camera_above, simulate_surface_cloud
from pipelines.samples import rig_session

K = np.array([[1800.0, 0.0, 320.0], [0.0, 1800.0, 240.0], [0.0, 0.0, 1.0]])
T_TRUE = camera_above([0.003, -0.002, 0.022], 0.25, (np.deg2rad(5.0), np.deg2rad(-4.0)), np.deg2rad(37.0))
T_START = geometry.perturb(T_TRUE, [0.0015, -0.001, 0.001, 0.02, -0.02, 0.02])


def o3d_icp(points, model, T0):
    """One open3d point-to-plane ICP (legacy registration_icp, 2 mm, 30 iterations) of the cloud
    against the model's dense surface sample: returns T_cam_phantom."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.target.points))
    dst.normals = o3d.utility.Vector3dVector(model.target.normals)
    T = reg.registration_icp(src, dst, 2e-3, geometry.invert_transform(T0),
                             reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=30)).transformation
    return geometry.invert_transform(np.asarray(T))


def errors(T):
    dt, dr = geometry.pose_error(T, T_TRUE)
    return dt * 1e3, np.degrees(dr)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--counts", type=int, nargs="+", default=[250, 1000, 4000, 16000])
    ap.add_argument("--noise-mm", type=float, nargs="+", default=[0.05, 0.1, 0.3])
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats")
    args = ap.parse_args()
    t_start = time.perf_counter()
    mesh = load_mesh(rig_session.ensure_sample_session(progress=False) / "meshes" / "phantom.stl", units="mm")
    model = prepare_phantom(mesh)

    print("# Surface registration: pose error and time\n")
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; phantom 60 × 40 × 24 mm seen from "
          f"250 mm, 640 × 480 px, drape 0.3 mm below its base; {args.seeds} seeds per row; 1 mm voxels, then at "
          "most N points.\n")
    print("| σ along the rays (mm) | N points | translation error (mm) | rotation error (°) | predicted σ: "
          "translation (mm) / rotation (°) | open3d ICP: translation (mm) / rotation (°) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for noise in args.noise_mm:
        clouds = [simulate_surface_cloud(mesh, T_TRUE, K, noise_m=noise * 1e-3, seed=s).points
                  for s in range(args.seeds)]
        for n in args.counts:
            ours, sig, icp = [], [], []
            for s, P in enumerate(clouds):
                res = register_surface(P, model, T_init=T_START, max_points=n, min_overlap=0.2, seed=s)
                ours.append(errors(res.T_cam_phantom))
                sig.append((np.sqrt(np.trace(res.covariance[:3, :3])) * 1e3,
                            np.degrees(np.sqrt(np.trace(res.covariance[3:, 3:])))))
                used = P[downsample_cloud(P, 1e-3, n, seed=s)]
                icp.append(errors(o3d_icp(used, model, T_START)))
            o, g, c = np.median(ours, axis=0), np.median(sig, axis=0), np.median(icp, axis=0)
            print(f"| {noise:g} | {n} | {o[0]:.4f} | {o[1]:.4f} | {g[0]:.4f} / {g[1]:.4f} | {c[0]:.4f} / {c[1]:.4f} |")

    print("\n| N points | register surface, search (ms) | register surface, from a start (ms) | one open3d ICP "
          "(ms) | ratio search / ICP | ratio start / ICP |")
    print("|---:|---:|---:|---:|---:|---:|")
    P = simulate_surface_cloud(mesh, T_TRUE, K, noise_m=1e-4, seed=0).points
    for n in args.counts:
        used = P[downsample_cloud(P, 1e-3, n)]
        fns = {"search": lambda: register_surface(used, model, max_points=n, min_overlap=0.2),
               "start": lambda: register_surface(used, model, T_init=T_START, max_points=n, min_overlap=0.2),
               "icp": lambda: o3d_icp(used, model, T_START)}
        times = {k: [] for k in fns}
        for _ in range(args.repeat):
            for k, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
        m = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
        print(f"| {n} | {m['search']:.0f} | {m['start']:.0f} | {m['icp']:.1f} | {m['search'] / m['icp']:.0f} | "
              f"{m['start'] / m['icp']:.0f} |")
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        downsample_cloud(P, 1e-3, 20000)
    print(f"\nAll three get the same N points; downsampling the whole cloud ({len(P)} points, every pixel) to 1 mm "
          f"voxels takes another {(time.perf_counter() - t0) / args.repeat * 1e3:.0f} ms. "
          f"Bench time {time.perf_counter() - t_start:.0f} s.")


if __name__ == "__main__":
    main()
