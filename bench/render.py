#!/usr/bin/env python3
"""Label rendering time per frame: ours (one reused renderer, full labels) against plain pyrender
renders of the same scene, in the same run, on OSMesa.

Two scenes, each printed as a Markdown table (ms/frame: the median over the frames; the methods
take turns in blocks of all frames, order A B … then … B A, so that load from other processes
hits them alike, while each renders its frames back to back as in a real run):

1. **Synthetic** (``--coverage``, ``--phantom-resolution``): a drill (cylinder + cone) sweeping
   across a phantom (rounded box), pinhole camera 1920×1080, at the distance where the objects
   cover about 5 % and 20 % of the frame. Columns: baseline = ``OffscreenRenderer(1920, 1080)
   .render(scene, SEG)`` of both objects (meshes uploaded with pyrender's defaults; the same
   renderer and scene reused, node poses set per frame), mask decoded from the colours and depth
   read back; baseline + cache fix = the same with pyrender's shader-program cache keyed
   without the OSMesa context pointer (``pipelines.render.backends._stable_program_cache``);
   ours; ours on the raycast backend (open3d, no OpenGL), for reference.
2. **Sample session** (``--session``): the drilling sequence of the sample session
   (datasets/sample_session.md; its cached copy, else generated): its drill and phantom meshes,
   the left camera model (640×480, plumb_bob distortion) and the ground-truth T_left_drill and
   T_left_phantom at every ``--session-step``-th frame; and the same scene at 1920×1080 (K
   scaled per axis about pixel corners, c' = (c + 0.5)·s − 0.5, same distortion). Plain
   pyrender renders the pinhole image at the camera's size with K (no distortion: less work
   than the labels need), with the cache fix: depth-only (``RenderFlags.DEPTH_ONLY``), SEG
   (flat colours, mask + depth) and colour + depth (one directional light).

Ours is :meth:`pipelines.render.LabelRenderer.render` (backend pyrender, defaults: levels of
detail within 0.25 px, an object whose pose is bit-identical to the previous frame's reused):
ids, depth, visible fractions, boxes and keypoints, warped to the distorted image where the
camera has distortion. The sample-session table also times ours without reuse (every object
drawn every frame) and ours exact (full meshes, no reuse), and the speed-ups are those of ours
with the defaults.
"""

import argparse
import os
import platform
import time
from pathlib import Path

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
    """One full-frame plain pyrender render per frame with a reused OffscreenRenderer and scene.

    mode: 'seg' (RenderFlags.SEG, flat colours → mask, + depth), 'depth' (DEPTH_ONLY) or 'rgbd'
    (colour + depth, one directional light); Kb, (Wb, Hb): the pinhole camera; fix_cache: key
    pyrender's shader cache without the OSMesa context pointer."""

    def __init__(self, mesh_list, mode="seg", fix_cache=False, Kb=K, size=(W, H)):
        import pyrender
        import trimesh
        self.pr, self.mode = pyrender, mode
        self.scene = pyrender.Scene(bg_color=[0, 0, 0, 0])
        self.nodes = [self.scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(V, F, process=False)))
                      for V, F in mesh_list]
        cam = pyrender.IntrinsicsCamera(Kb[0, 0], Kb[1, 1], Kb[0, 2] + 0.5, Kb[1, 2] + 0.5, znear=0.05, zfar=2.0)
        self.scene.add(cam, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        if mode == "rgbd":
            self.scene.add(pyrender.DirectionalLight(intensity=3.0), pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        self.r = pyrender.OffscreenRenderer(*size)
        if fix_cache:
            from pipelines.render.backends import _stable_program_cache
            self.r._renderer._program_cache = _stable_program_cache(self.r._renderer._program_cache)
        self.seg = {n: np.array([k + 1, 0, 0]) for k, n in enumerate(self.nodes)}

    def render(self, P):
        for n, T in zip(self.nodes, P):
            self.scene.set_pose(n, T)
        F = self.pr.RenderFlags
        if self.mode == "depth":
            return None, self.r.render(self.scene, F.DEPTH_ONLY)
        if self.mode == "rgbd":
            return self.r.render(self.scene)
        color, depth = self.r.render(self.scene, F.SEG | F.SKIP_CULL_FACES, self.seg)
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


def synthetic_table(args):
    """The synthetic scene's table (1920×1080 pinhole, ``args.coverage`` × phantom resolutions)."""
    from pipelines.io import CameraModel
    from pipelines.render import LabelRenderer
    from pipelines.render.labels import camera_plan
    plan = camera_plan(CameraModel(K, np.zeros(5), W, H))
    print(f"## synthetic scene, {W}×{H} pinhole ({args.frames} frames × {args.repeat}, median)\n")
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
          "ours: labels with visible fractions, boxes and keypoints; the OpenGL framebuffer was allocated "
          f"{resizes} time(s) per run.\n")


def session_scene(folder=None, step=3):
    """(meshes [(V m, F)], CameraModel of the left camera, frames [(2, 4, 4) T_left_drill,
    T_left_phantom], folder) of the sample session's drilling sequence, every ``step``-th frame."""
    from pipelines.io.camera_yaml import read_camera_yaml
    from pipelines.io.mesh import load_mesh
    from pipelines.io.tum import read_tum
    from pipelines.samples import rig_session
    need = ["meshes/drill.stl", "meshes/phantom.stl", "ground_truth/left.yaml",
            "ground_truth/drilling_left_drill.tum", "ground_truth/drilling_left_phantom.tum"]
    if folder is None:
        folder = rig_session.cache_root() / "sample_session"
        if not all((folder / n).is_file() for n in need):
            folder = rig_session.ensure_sample_session(progress=False)
    folder = Path(folder)
    mesh_list = []
    for name in ("drill", "phantom"):
        m = load_mesh(folder / "meshes" / f"{name}.stl", "mm")
        mesh_list.append((np.asarray(m.vertices), np.asarray(m.triangles)))
    model = read_camera_yaml(folder / "ground_truth" / "left.yaml")
    drill, phantom = (read_tum(folder / "ground_truth" / f"drilling_left_{n}.tum") for n in ("drill", "phantom"))
    n = min(len(drill.T), len(phantom.T))
    frames = [np.stack([drill.T[i], phantom.T[i]]) for i in range(0, n, step)]
    return mesh_list, model, frames, folder


def scaled_model(model, width, height):
    """The camera ``model`` for a ``width`` × ``height`` image: fx, cx scaled by width / W, fy, cy by
    height / H about pixel corners (c' = (c + 0.5)·s − 0.5); the same distortion."""
    from pipelines.io import CameraModel
    sx, sy = width / model.width, height / model.height
    Ks = model.K.copy()
    Ks[0, 0], Ks[0, 2] = model.K[0, 0] * sx, (model.K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 1], Ks[1, 2] = model.K[1, 1] * sy, (model.K[1, 2] + 0.5) * sy - 0.5
    return CameraModel(Ks, model.dist.copy(), width, height)


def session_table(args):
    """The sample session's table: ours against plain pyrender depth-only, SEG and colour+depth,
    at 640×480 and 1920×1080."""
    from pipelines.render import LabelRenderer
    from pipelines.render.labels import camera_plan
    mesh_list, model, frames, folder = session_scene(args.session, args.session_step)
    faces = sum(len(F) for _, F in mesh_list)
    print(f"## sample session scene (drilling, left camera, {len(frames)} frames × {args.repeat}, median; "
          f"{faces} faces; {folder})\n")
    print("| size | coverage | plain depth-only (ms) | plain SEG (ms) | plain colour+depth (ms) | ours (ms) "
          "| ours, no reuse (ms) | ours exact, no reuse (ms) | × depth-only | × SEG | × colour+depth |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    kps = [{"tip": [0.0, 0.0, 0.15]}, {}]
    lod_lines = []
    for size in args.session_size:
        m = scaled_model(model, *size)
        plan = camera_plan(m)
        variants = [LabelRenderer(mesh_list, [1, 2], ["drill", "phantom"], kps, "pyrender", **kw)
                    for kw in ({}, {"reuse": False}, {"reuse": False, "lod_tolerance_px": 0})]
        ours = variants[0]
        base = [Baseline(mesh_list, mode, True, m.K, size) for mode in ("depth", "seg", "rgbd")]
        cov = np.mean([np.count_nonzero(ours.render(plan, P).mask) for P in frames]) / (size[0] * size[1])
        t = median_ms([b.render for b in base] + [(lambda r: lambda P: r.render(plan, P))(r) for r in variants],
                      frames, args.repeat)
        t_ours = t[3]
        print(f"| {size[0]}×{size[1]} | {100 * cov:.1f} % | " + " | ".join(f"{x:.1f}" for x in t) + " | "
              + " | ".join(f"{x / t_ours:.2f}×" for x in t[:3]) + " |")
        drawn = sorted({tuple(ours.render(plan, P) and ours.last_levels) for P in frames})
        lod_lines.append(f"{size[0]}×{size[1]}: Hausdorff distance of each level of detail (drill; phantom): "
                         + "; ".join(", ".join(f"{h * 1e3:.4f}" for h in e) for e in ours.lod_error)
                         + f" mm; levels drawn (drill, phantom): {', '.join(map(str, drawn))}")
        for r in base + variants:
            r.close()
    print("\nplain pyrender: pinhole render at the camera's size with K, both objects, pyrender's default mesh "
          "upload, shader cache fixed; ours: labels of the distorted image (ids, depth, visible fractions, boxes, "
          "keypoints); × = plain / ours with the defaults (levels of detail within "
          f"{ours.lod_tolerance_px:g} px, unchanged poses reused: the phantom's pose is the same in every frame).\n")
    for line in lod_lines:
        print(f"- {line}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coverage", type=float, nargs="+", default=[0.05, 0.20])
    ap.add_argument("--phantom-resolution", type=int, nargs="+", default=[100, 30],
                    help="open3d sphere resolution of the phantom (faces ≈ 4·r²)")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--session", type=Path, default=None,
                    help="sample session folder (default: the cached one, generated if missing)")
    ap.add_argument("--session-step", type=int, default=3, help="use every n-th drilling frame")
    ap.add_argument("--session-size", type=lambda s: tuple(int(v) for v in s.split("x")), nargs="+",
                    default=[(640, 480), (1920, 1080)], help="image sizes WxH of the session scene")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--skip-session", action="store_true")
    args = ap.parse_args(argv)
    print(f"# label rendering (python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"pyrender on {os.environ['PYOPENGL_PLATFORM']})\n")
    if not args.skip_synthetic:
        synthetic_table(args)
    if not args.skip_session:
        session_table(args)


if __name__ == "__main__":
    main()
