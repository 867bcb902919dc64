"""Synthetic sessions and labels for tests and benchmarks of the packager, without OpenGL.

:func:`sphere_labels` labels each object as a sphere of known radius centred on its origin
(exact ray–sphere depth, nearest sphere wins the mask): frames have the structure of real
labels (smooth depth, object regions, occlusions, absent objects) and depend only on the
session's poses, so any slice of a session gives the same labels for the same frame.
:func:`write_synthetic_session` writes a session folder (camera YAMLs, textured PNG frames,
TUM poses, tiny meshes, optionally a stereo pair) that :func:`pipelines.session.read_session`
reads.
"""

import functools
from pathlib import Path

import numpy as np

from ..render.labels import KEYPOINT_DEPTH_TOLERANCE_M

#: radius (m) of the sphere standing for the k-th object (k = 0, 1, ...)
SPHERE_RADIUS_M = (0.012, 0.03, 0.02, 0.025)


def _bbox(m):
    ys, xs = np.nonzero(m)
    if xs.size == 0:
        return np.full(4, -1, np.int32)
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.int32)


def _sphere_roi(K, c, r, width, height):
    """Pixel rectangle (x0, y0, x1, y1) covering the image of a sphere (centre c, radius r, in
    front of the camera), clipped to the image; None when it misses the image."""
    corners = c + r * np.array([[sx, sy, -1.0] for sx in (-1, 1) for sy in (-1, 1)]) * np.sqrt(2)
    corners[:, 2] = np.maximum(corners[:, 2], 1e-6)
    uv = (K[:2, :2] @ (corners[:, :2] / corners[:, 2:]).T).T + K[:2, 2]
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def sphere_frame_labels(key, index, frame_time, K, width, height, names, ids, T_cam_obj, keypoints_obj):
    """FrameLabels (:mod:`pipelines.render`) of one frame with every object a sphere.

    K (3, 3) pinhole intrinsics (no distortion); names, ids: objects in id order; T_cam_obj
    (N, 4, 4), NaN rows = absent; keypoints_obj: {name: {keypoint: (3,) m}}. Depth is the
    camera-frame z of the nearest sphere hit through each pixel centre, 0 elsewhere.
    """
    from ..render import FrameLabels
    n = len(names)
    present = np.isfinite(T_cam_obj).all(axis=(1, 2))
    id_arr = np.asarray(ids, np.uint16)
    depth = np.zeros((height, width), np.float32)
    mask = np.zeros((height, width), np.uint16)
    px_all = np.zeros(n, np.int64)
    bbox_obj = np.full((n, 4), -1, np.int32)
    for j in np.flatnonzero(present):
        c = T_cam_obj[j, :3, 3]
        r = SPHERE_RADIUS_M[j % len(SPHERE_RADIUS_M)]
        roi = _sphere_roi(K, c, r, width, height) if c[2] > r else None
        if roi is None:
            continue
        x0, y0, x1, y1 = roi
        v, u = np.mgrid[y0:y1, x0:x1]
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
        rr = np.einsum("hwc,hwc->hw", rays, rays)
        b = rays @ c
        disc = b * b - rr * (c @ c - r * r)
        hit = disc >= 0
        z = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0))) / rr, 0).astype(np.float32)   # camera-frame z
        hit &= z > 0
        d, m = depth[y0:y1, x0:x1], mask[y0:y1, x0:x1]
        nearer = hit & ((d == 0) | (z < d))                  # nearest sphere wins
        d[nearer], m[nearer] = z[nearer], id_arr[j]
        px_all[j] = hit.sum()
        box = _bbox(hit)
        bbox_obj[j] = box + [x0, y0, 0, 0] if box[0] >= 0 else box
    px_visib = np.array([(mask == i).sum() for i in id_arr], np.int64)
    kp_names, kp_obj, kp_uv, kp_z, kp_vis = [], [], [], [], []
    for j, name in enumerate(names):
        for kname, p in keypoints_obj.get(name, {}).items():
            kp_names.append(f"{name}.{kname}")
            kp_obj.append(j)
            pc = T_cam_obj[j, :3, :3] @ p + T_cam_obj[j, :3, 3] if present[j] else np.full(3, np.nan)
            ok = present[j] and pc[2] > 0
            uv = (K[:2, :2] @ (pc[:2] / pc[2]) + K[:2, 2]) if ok else np.full(2, np.nan)
            vis = False
            if ok:
                iu, iv = int(round(uv[0])), int(round(uv[1]))
                if 0 <= iu < width and 0 <= iv < height:
                    d = depth[iv, iu]
                    vis = bool(d == 0 or d >= pc[2] - KEYPOINT_DEPTH_TOLERANCE_M)
            kp_uv.append(uv)
            kp_z.append(pc[2] if ok else np.nan)
            kp_vis.append(vis)
    return FrameLabels(
        camera=key, frame=int(index), time=float(frame_time), width=width, height=height, K=np.array(K, float),
        dist=np.zeros(5), objects=tuple(names), ids=id_arr, mask=mask, depth=depth, present=present,
        T_cam_obj=np.where(present[:, None, None], T_cam_obj, np.nan), px_visib=px_visib, px_all=px_all,
        visib_fract=np.where(px_all > 0, px_visib / np.maximum(px_all, 1), 0.0),
        bbox_visib=np.array([_bbox(mask == i) for i in id_arr], np.int32).reshape(n, 4),
        bbox_obj=bbox_obj,
        keypoint_names=tuple(kp_names), keypoint_object=np.array(kp_obj, np.int64),
        keypoints=np.array(kp_uv, float).reshape(-1, 2), keypoint_depth=np.array(kp_z, float),
        keypoint_visible=np.array(kp_vis, bool))


def sphere_labels(session, camera_key):
    """Labels for every frame of one camera of ``session`` with each object a sphere (see
    :func:`sphere_frame_labels`); yields ``(camera_key, frame_index, FrameLabels)`` like
    :func:`pipelines.render.render_session`, and can be passed as its ``labels`` argument
    to :func:`pipelines.dataset.package_session`."""
    cam = session.cameras[camera_key]
    names = list(session.objects)
    ids = [session.objects[n].id for n in names]
    kps = {n: o.keypoints for n, o in session.objects.items()}
    K = cam.model.P[:, :3] if cam.rectified else cam.model.K
    poses = np.stack([cam.poses[n] for n in names], axis=1)
    for i in range(len(cam)):
        yield camera_key, i, sphere_frame_labels(camera_key, i, cam.times[i], K, cam.model.width, cam.model.height,
                                                 names, ids, poses[i], kps)


@functools.lru_cache(maxsize=4)
def _texture(height, width, seed):
    import cv2
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (height + 64, width + 64, 3), dtype=np.uint8), (0, 0), 3)
    return (tex.astype(np.float32) - 128) * 3 + 128


def textured_frame(height, width, index, seed=0):
    """An RGB uint8 (H, W, 3) frame with the statistics of a camera image: a blurred random
    texture drifting with ``index``, a shading gradient and sensor noise (σ = 2 grey levels)."""
    tex = _texture(height, width, seed)
    dx, dy = (5 * index) % 64, (3 * index) % 64
    xx = np.arange(width, dtype=np.float32)
    img = tex[dy:dy + height, dx:dx + width] + 40 * np.sin(xx / 90 + index / 10)[None, :, None]
    img += 2.0 * np.random.default_rng([seed, index]).standard_normal(img.shape, dtype=np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_poses(n_frames):
    """(T_cam_drill, T_cam_phantom) (n, 4, 4): the drill sweeps across in front of the phantom."""
    from .. import geometry as g
    T_ph = g.make_transform(g.so3_exp([0.4, -0.3, 0.2]), [0.0, 0.01, 0.45])
    out = []
    for k in range(n_frames):
        u = k / max(n_frames - 1, 1)
        out.append(g.make_transform(g.so3_exp([1.9, 0.2 + 0.3 * u, -0.4]), [-0.05 + 0.1 * u, -0.01, 0.40]))
    return np.array(out), np.repeat(T_ph[None], n_frames, 0)


def write_synthetic_session(root, n_frames=6, size=(640, 480), stereo=False, seed=0, untracked=(-1,)):
    """Write a session folder under ``root``: camera ``left`` (and ``right`` with a stereo YAML
    when ``stereo``), objects drill (id 1, keypoint ``tip``) and phantom (id 2), textured PNG
    frames of ``size`` (W, H), poses at the frame times; the drill is untracked in the frames
    ``untracked`` (indices). Returns the path of session.yaml."""
    import cv2

    from .. import geometry as g
    from ..io import (CameraModel, write_camera_yaml, write_frames_csv, write_session_yaml, write_stereo_yaml,
                      write_tum)
    root = Path(root)
    W, H = size
    K = np.array([[820.0, 0, W / 2 - 18.7], [0, 790.0, H / 2 + 17.8], [0, 0, 1]])
    for d in ("meshes", "calib", "poses"):
        (root / d).mkdir(parents=True, exist_ok=True)
    tetra = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n" \
            "element face 4\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n0 10 0\n0 0 10\n" \
            "3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    for name in ("drill", "phantom"):
        (root / "meshes" / f"{name}.ply").write_text(tetra)
    times = 1000.0 + np.arange(n_frames) / 30.0
    T_dr, T_ph = synthetic_poses(n_frames)
    keep = np.ones(n_frames, bool)
    keep[list(untracked)] = False
    T_right_left = g.make_transform(g.so3_exp([0.0, -0.05, 0.0]), [-0.06, 0.0, 0.0])
    cams = {"left": np.eye(4)}
    if stereo:
        cams["right"] = T_right_left
    doc = {"name": "synthetic", "cameras": {}, "poses": {},
           "objects": {"drill": {"mesh": "meshes/drill.ply", "units": "mm", "id": 1, "keypoints": {"tip": [0.0, 0.0, 0.115]}},
                       "phantom": {"mesh": "meshes/phantom.ply", "units": "mm", "id": 2}}}
    for c, (key, T_c_left) in enumerate(cams.items()):
        (root / key).mkdir(exist_ok=True)
        write_camera_yaml(root / "calib" / f"{key}.yaml", CameraModel(K, [-0.05, 0.01, 0.0003, -0.0002, 0.0], W, H, name=key))
        for i, t in enumerate(times):
            cv2.imwrite(str(root / key / f"f{i:04d}.png"), textured_frame(H, W, i, seed + c)[:, :, ::-1])
        write_frames_csv(root / key / "frames.csv", [f"f{i:04d}.png" for i in range(len(times))], times)
        write_tum(root / "poses" / f"{key}_drill.tum", times[keep], (T_c_left @ T_dr)[keep])
        write_tum(root / "poses" / f"{key}_phantom.tum", times, T_c_left @ T_ph)
        doc["cameras"][key] = {"camera": f"calib/{key}.yaml", "frames": f"{key}/frames.csv"}
        doc["poses"][key] = {"drill": f"poses/{key}_drill.tum", "phantom": f"poses/{key}_phantom.tum"}
    if stereo:
        R, T = T_right_left[:3, :3], T_right_left[:3, 3]
        st = {"image_width": W, "image_height": H, "left_camera": "left", "right_camera": "right", "units": "m",
              "R": R.tolist(), "T": T.tolist(), "T_right_left": T_right_left.tolist(),
              "E": (g.skew(T) @ R).tolist(), "F": np.eye(3).tolist(), "baseline_m": float(np.linalg.norm(T)),
              "R1": np.eye(3).tolist(), "R2": np.eye(3).tolist(), "P1": np.hstack([K, np.zeros((3, 1))]).tolist(),
              "P2": np.hstack([K, np.zeros((3, 1))]).tolist(), "Q": np.eye(4).tolist(), "rms_px": 0.0, "n_pairs": 0}
        write_stereo_yaml(root / "calib" / "stereo.yaml", st)
        doc["stereo"] = "calib/stereo.yaml"
    return write_session_yaml(root / "session.yaml", doc)
