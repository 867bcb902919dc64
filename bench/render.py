#!/usr/bin/env python3
"""Label rendering time per 1920×1080 frame: ours (region of interest, one reused renderer,
full labels) against a plain full-frame pyrender render of the same scene, in the same run.

Scene: a drill (cylinder + cone) sweeping across a phantom (rounded box), pinhole camera
1920×1080, OSMesa. The distance is set so that the objects cover about 5 % and 20 % of the
frame. Prints a Markdown table: coverage, faces, ms/frame (median over the frames; the
methods take turns in blocks of all frames, so that load from other processes hits them alike) of

- baseline: ``OffscreenRenderer(1920, 1080).render(scene, SEG)`` of both objects each frame (meshes
  uploaded with pyrender's defaults; the same renderer and scene reused, node poses set per
  frame), mask decoded from the colours and depth read back: mask + depth only, no visible
  fractions, boxes or keypoints;
- baseline + cache fix: the same with pyrender's shader-program cache keyed without the OSMesa
  context pointer (see ``pipelines.render.backends._stable_program_cache``);
- ours: :meth:`pipelines.render.LabelRenderer.render` (each object rendered alone in the
  rectangle of its projected convex hull and composited; visible fractions, boxes, keypoints);
- ours on the raycast backend (open3d, no OpenGL), for reference;

and the speed-ups baseline / ours.
"""

import argparse
import os
import platform
import time

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

W, H = 1920, 1080
K = np.array([[2200.0, 0.0, 961.7], [0.0, 2190.0, 538.2], [0.0, 0.0, 1.0]])


def meshes(resolution=100):
    """Drill (~3k faces) and phantom (about 4·resolution² faces: 40k at 100) in metres."""
    import open3d as o3d
    body = o3d.geometry.TriangleMesh.create_cylinder(radius=6.0, height=100.0, resolution=64, split=20)
    body.translate((0, 0, 50.0))
    tip = o3d.geometry.TriangleMesh.create_cone(radius=6.0, height=15.0, resolution=64, split=4)
    tip.translate((0, 0, 100.0))
    drill = body + tip
    ph = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    V = np.asarray(ph.vertices)
    V = np.sign(V) * np.abs(V) ** 0.5 * [40.0, 30.0, 20.0]          # a rounded box, 80×60×40 mm
    ph.vertices = o3d.utility.Vector3dVector(V)
    out = []
    for m in (drill, ph):
        out.append((np.asarray(m.vertices) * 1e-3, np.asarray(m.triangles)))
    return out


def poses(n, z):
    from pipelines import geometry as g
    T_ph = g.make_transform(g.so3_exp([0.4, -0.3, 0.2]), [0.0, 0.0, z])
    out = []
    for k in range(n):
        u = k / max(n - 1, 1)
        R = g.so3_exp([1.9, 0.2 + 0.3 * u, -0.4])
        out.append(np.stack([g.make_transform(R, [(-0.08 + 0.16 * u) * z / 0.45, -0.01, z - 0.07]), T_ph]))
    return out


class Baseline:
    """One full-frame SEG render per frame with a reused OffscreenRenderer and scene."""

    def __init__(self, mesh_list, fix_cache=False):
        import pyrender
        import trimesh
        self.pr = pyrender
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 0])
        self.nodes = [self.scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(V, F, process=False)))
                      for V, F in mesh_list]
        cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.05, zfar=2.0)
        self.scene.add(cam, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        self.r = pyrender.OffscreenRenderer(W, H)
        if fix_cache:
            from pipelines.render.backends import _stable_program_cache
            self.r._renderer._program_cache = _stable_program_cache(self.r._renderer._program_cache)
        self.seg = {n: np.array([k + 1, 0, 0]) for k, n in enumerate(self.nodes)}

    def render(self, P):
        for n, T in zip(self.nodes, P):
            self.scene.set_pose(n, T)
        flags = self.pr.RenderFlags.SEG | self.pr.RenderFlags.SKIP_CULL_FACES
        color, depth = self.r.render(self.scene, flags, self.seg)
        return color[..., 0].astype(np.uint16), depth

    def close(self):
        self.r.delete()


def median_ms(fns, frames, repeat):
    """Median ms per frame of each function. The functions take turns in blocks of all frames
    (``repeat`` rounds, order A B … then … B A), so that background load hits them alike while
    each renders its frames back to back, as in real use: switching OSMesa contexts on every
    frame would add a cost that neither pays in a real run."""
    for fn in fns:
        fn(frames[0])                                         # warm-up (context, uploads)
    times = [[] for _ in fns]
    for r in range(repeat):
        order = list(zip(fns, times))
        for fn, ts in (order if r % 2 == 0 else order[::-1]):
            fn(frames[0])                                     # this context current again
            for P in frames:
                t = time.perf_counter()
                fn(P)
                ts.append(time.perf_counter() - t)
    return [1e3 * float(np.median(ts)) for ts in times]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coverage", type=float, nargs="+", default=[0.05, 0.20])
    ap.add_argument("--phantom-resolution", type=int, nargs="+", default=[100, 30],
                    help="open3d sphere resolution of the phantom (faces ≈ 4·r²)")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    from pipelines.io import CameraModel
    from pipelines.render import LabelRenderer
    from pipelines.render.labels import camera_plan
    plan = camera_plan(CameraModel(K, np.zeros(5), W, H))
    print(f"# label rendering per {W}×{H} frame (python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"pyrender on {os.environ['PYOPENGL_PLATFORM']}, {args.frames} frames × {args.repeat}, median)\n")
    print("| coverage | faces | baseline (ms) | baseline + cache fix (ms) | ours (ms) | speed-up "
          "| speed-up vs cache fix | ours raycast (ms) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    resizes = 0
    for res in args.phantom_resolution:
        mesh_list = meshes(res)
        kps = [{"tip": [0, 0, 0.115]}, {}]
        ours = LabelRenderer(mesh_list, [1, 2], ["drill", "phantom"], kps, "pyrender", roi=True)
        ray = LabelRenderer(mesh_list, [1, 2], ["drill", "phantom"], kps, "raycast", roi=True)
        base, fixed = Baseline(mesh_list), Baseline(mesh_list, fix_cache=True)
        faces = sum(len(F) for _, F in mesh_list)
        for target in args.coverage:
            z = 0.45
            for _ in range(4):                                # distance for the wanted coverage
                cov = np.mean([np.count_nonzero(ours.render(plan, P).mask) for P in poses(5, z)]) / (W * H)
                z *= np.sqrt(cov / target)
            frames = poses(args.frames, z)
            cov = np.mean([np.count_nonzero(ours.render(plan, P).mask) for P in frames]) / (W * H)
            t_base, t_fixed, t_ours = median_ms([base.render, fixed.render, lambda P: ours.render(plan, P)],
                                                frames, args.repeat)
            t_ray, = median_ms([lambda P: ray.render(plan, P)], frames[::4], 1)
            print(f"| {100 * cov:.1f} % | {faces} | {t_base:.1f} | {t_fixed:.1f} | {t_ours:.1f} | {t_base / t_ours:.2f}× | "
                  f"{t_fixed / t_ours:.2f}× | {t_ray:.0f} |")
        resizes = max(resizes, ours.backend.n_resizes)
        for r in (base, fixed, ours, ray):
            r.close()
    print(f"\nbaseline: one SEG render of both objects at {W}×{H} per frame (mask + depth, nothing else); "
          "ours: each present object rendered alone in the rectangle of its projected convex hull and "
          "composited, with visible fractions, boxes and keypoints; the OpenGL buffer was re-allocated at most "
          f"{resizes} times per run.")


if __name__ == "__main__":
    main()
