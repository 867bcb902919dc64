"""Per-frame labels of a session (fields in :mod:`pipelines.render`): camera plans (how a
CameraModel's image is rendered), the region-of-interest renderer and the session iterator.

Per frame, each present object's pixel rectangle is that of its projected convex hull (plus
ROI_MARGIN_PX). With the pyrender backend (``passes='auto'``) overlapping rectangles form
groups and each group is drawn in one OpenGL pass (ids + depth, nearest wins by the depth
test) into a pinhole canvas; with ``passes='per-object'`` (and always with the raycast backend)
each object is rendered alone inside its rectangle and composited, nearest wins, on the CPU.
The canvas is then warped to the labelled image (distorted cameras; only the output pixels that
read from the drawn rectangles) or is the labelled image itself. The object rendered alone is
what BOP's visib_fract divides by (Hodaň et al., "BOP: Benchmark for 6D Object Pose
Estimation", ECCV 2018): px_all adds to the visible pixels those of the object alone that the
final mask gives to another object, looked at only where a nearer object's rectangle overlaps
(elsewhere nothing can hide it); the one-pass path gets them from per-object stencil bits and
redraws an object only where a rectangle of an object drawn before it overlaps its own. Both
paths give the same labels (tested). Rendering a rectangle or the whole image
gives the same pixels (tested), so ``roi=False`` only costs time.

Levels of detail (pyrender backend, ``lod_tolerance_px`` > 0): at load, each mesh of at least
LOD_MIN_FACES triangles gets coarser versions (quadric edge-collapse decimation to 1/2, 1/4, …
of its triangles; Garland & Heckbert, "Surface Simplification Using Quadric Error Metrics",
SIGGRAPH 1997), each with its measured two-sided Hausdorff distance h to the full mesh (m). Per
frame an object is drawn with its coarsest level whose h, seen at the nearest depth z_min of the
object's convex hull, spans at most the tolerance: h · max(fx, fy) / z_min ≤ lod_tolerance_px.
Silhouettes then move by at most that (plus the error of measuring h on sampled points), so
masks differ from the full meshes' only on pixels whose centres lie that close to a boundary, and
depth by at most h along the surface normal (more along a grazing ray). 0 draws the full meshes.

Reuse (``reuse=True``): when an object is drawn as in the previous frame (bit-identical pose,
same level, rectangle and camera), the frame is rendered object by object and that object's last
render alone (already warped to the labelled image) is used again; see :class:`LabelRenderer`.
"""

import hashlib
import math
import os
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RenderError
from ..geometry import check_transform

#: results computed once per process, possibly ahead of use in a background thread: key → Future
_FUTURES = {}
_FUTURES_LOCK = threading.Lock()
_SETUP_POOL = None


def _once(key, fn, *args):
    """The Future of ``fn(*args)``, computed once per process for ``key``: submitted to a small
    background thread pool the first time (OpenCV and open3d release the GIL while they work), so
    that a caller that asks early (:meth:`SessionLabels.check`) has it ready when the renderer
    needs it; later calls get the same Future. A failed computation raises from ``result()``."""
    global _SETUP_POOL
    with _FUTURES_LOCK:
        fut = _FUTURES.get(key)
        if fut is None:
            if _SETUP_POOL is None:
                from concurrent.futures import ThreadPoolExecutor
                _SETUP_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="ambfpp-render-setup")
            fut = _FUTURES[key] = _SETUP_POOL.submit(fn, *args)
        return fut


def forget_setup() -> None:
    """Drop the camera plans and levels of detail this process keeps (:func:`_once`), so the
    next render prepares them again (levels are then read from :func:`lod_store`)."""
    with _FUTURES_LOCK:
        _FUTURES.clear()

#: pixels added around the rectangle of each object's projected convex hull before it is rendered
ROI_MARGIN_PX = 2
#: a keypoint is hidden when the rendered surface at its pixel is nearer by more than this (m)
KEYPOINT_DEPTH_TOLERANCE_M = 2e-3
#: output blocks (px) of the lookup that finds which distorted pixels a render rectangle feeds
WARP_BLOCK_PX = 16
#: an undistorted pixel whose re-distortion misses its pixel by more than this is left unlabelled
UNDISTORT_TOLERANCE_PX = 1e-3
#: how LabelRenderer draws a frame: one pass per group of overlapping objects, or each object alone
PASSES = ("auto", "per-object")
#: default bound (px) on how far a level of detail may move a silhouette (see the module docstring)
LOD_TOLERANCE_PX = 0.25
#: meshes with fewer triangles get no levels of detail (they cost little to rasterise)
LOD_MIN_FACES = 1000
#: at most this many levels of detail per mesh (1/2, 1/4, … of the triangles)
LOD_MAX_LEVELS = 5
#: points sampled uniformly on each surface to measure the Hausdorff distance (plus all vertices)
LOD_SAMPLES = 30000


@dataclass
class FrameLabels:
    """Labels of one frame of one camera; fields, dtypes and shapes in :mod:`pipelines.render`."""

    camera: str
    frame: int
    time: float
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    objects: tuple
    ids: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    present: np.ndarray
    T_cam_obj: np.ndarray
    px_visib: np.ndarray
    px_all: np.ndarray
    visib_fract: np.ndarray
    bbox_visib: np.ndarray
    bbox_obj: np.ndarray
    keypoint_names: tuple = ()
    keypoint_object: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    keypoint_depth: np.ndarray = field(default_factory=lambda: np.zeros(0))
    keypoint_visible: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


@dataclass
class CameraPlan:
    """How the labelled image of a camera is rendered.

    width, height: the labelled image; K (3, 3), dist (n,): its intrinsics and distortion (for
    cv2.projectPoints); R (3, 3): rotation applied to every pose (rectification, else identity);
    cam (fx, fy, cx, cy) and size (Wv, Hv): the undistorted pinhole image that is rendered;
    map_xy (H, W, 2) int16: for each labelled pixel the pinhole pixel (x, y) it takes its label
    from (−1, −1: none; cv2.remap's CV_16SC2 map), or None when the pinhole image is the
    labelled image; block_lo,
    block_hi (Bh, Bw, 2): per WARP_BLOCK_PX block of labelled pixels the range of pinhole
    pixels (x, y) they read.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    cam: tuple
    size: tuple
    map_xy: np.ndarray = None
    block_lo: np.ndarray = None
    block_hi: np.ndarray = None
    regions: dict = field(default_factory=dict, repr=False, compare=False)   # _output_region's cache

    @property
    def warped(self):
        return self.map_xy is not None


def cached_camera_plan(model, rectified=False):
    """:func:`camera_plan`, computed once per process for a camera model (by its parameters) and
    possibly ahead of use (:func:`prefetch_camera_plans`)."""
    parts = [model.width, model.height, bool(rectified)]
    for a in ((model.P, model.R) if rectified else (model.K, model.dist)):
        parts.append(np.asarray(a, np.float64).tobytes())
    return _once(("plan", *parts), camera_plan, model, rectified)


def prefetch_camera_plans(session, camera_keys=None) -> None:
    """Start computing the camera plans of ``camera_keys`` (None: all) of a session in the
    background (an undistortion map takes ~0.2 s a 640×480 camera), for the renders that follow."""
    for key in (session.cameras if camera_keys is None else camera_keys):
        cam = session.cameras[key]
        cached_camera_plan(cam.model, cam.rectified)


def camera_plan(model, rectified=False):
    """The :class:`CameraPlan` of a :class:`pipelines.io.CameraModel`.

    rectified: the frames are rectified: render with P[:, :3] after rotating poses by R, no
    distortion, no warp. Otherwise, with zero distortion the image is rendered as is with K;
    with distortion an undistorted pinhole image (same fx, fy; principal point and size chosen
    so that every distorted pixel's undistorted position, from ``cv2.undistortPoints`` iterated
    to 1e-14, lies inside it with a 2 px border) is rendered and each distorted pixel takes the
    label of the pinhole pixel nearest its undistorted position. K's skew is ignored, as
    OpenCV's projectPoints and undistortPoints ignore it.
    """
    W, H = model.width, model.height
    if rectified:
        Kr = np.array(model.P[:, :3], dtype=np.float64)
        return CameraPlan(W, H, Kr, np.zeros(5), model.R.copy(), (Kr[0, 0], Kr[1, 1], Kr[0, 2], Kr[1, 2]), (W, H))
    K, dist = model.K, model.dist
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not np.any(dist):
        return CameraPlan(W, H, K.copy(), dist.copy(), np.eye(3), (fx, fy, cx, cy), (W, H))
    import cv2
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    xn = cv2.undistortPoints(pix, K, dist, R=np.eye(3), P=np.eye(3), criteria=crit).reshape(-1, 2)
    back, _ = cv2.projectPoints(np.column_stack([xn, np.ones(len(xn))]), np.zeros(3), np.zeros(3), K, dist)
    miss = np.abs(back.reshape(-1, 2) - pix.reshape(-1, 2)).max(axis=1)
    ok = (miss <= UNDISTORT_TOLERANCE_PX) & np.all(np.isfinite(xn), axis=1)
    if not ok.any():
        raise RenderError(f"camera {model.name}: the distortion {dist.tolist()} cannot be inverted at any pixel")
    px, py = fx * xn[:, 0] + cx, fy * xn[:, 1] + cy
    ox, oy = math.floor(px[ok].min()) - 2, math.floor(py[ok].min()) - 2
    Wv, Hv = math.ceil(px[ok].max()) - ox + 3, math.ceil(py[ok].max()) - oy + 3
    if Wv * Hv > 16 * W * H:
        raise RenderError(f"camera {model.name}: the undistorted image would be {Wv}×{Hv} px for a "
                          f"{W}×{H} image; distortion {dist.tolist()} is too strong for a pinhole render")
    if max(Wv, Hv) > 32767:
        raise RenderError(f"camera {model.name}: the undistorted image would be {Wv}×{Hv} px (at most 32767 per side)")
    map_xy = np.where(ok[:, None], np.rint(np.column_stack([px - ox, py - oy])), -1).astype(np.int16).reshape(H, W, 2)
    lo, hi = _block_ranges(map_xy, ok.reshape(H, W))
    return CameraPlan(W, H, K.copy(), dist.copy(), np.eye(3), (fx, fy, cx - ox, cy - oy), (Wv, Hv), map_xy, lo, hi)


def _block_ranges(map_xy, ok):
    """Per WARP_BLOCK_PX block of output pixels, min and max of the (valid) source coordinates."""
    H, W = ok.shape
    b = WARP_BLOCK_PX
    Bh, Bw = -(-H // b), -(-W // b)
    lo = np.full((Bh * b, Bw * b, 2), np.inf, np.float32)
    hi = np.full((Bh * b, Bw * b, 2), -np.inf, np.float32)
    both = map_xy.astype(np.float32)
    lo[:H, :W] = np.where(ok[..., None], both, np.inf)
    hi[:H, :W] = np.where(ok[..., None], both, -np.inf)
    lo = lo.reshape(Bh, b, Bw, b, 2).min(axis=(1, 3))
    hi = hi.reshape(Bh, b, Bw, b, 2).max(axis=(1, 3))
    return lo, hi


def _output_region(plan, rect):
    """Output pixel rectangle (x0, y0, x1, y1) whose pixels may read from pinhole ``rect``, or None."""
    if not plan.warped:
        return rect
    rect = tuple(int(v) for v in rect)
    if rect in plan.regions:
        return plan.regions[rect]
    x0, y0, x1, y1 = rect
    lo, hi = plan.block_lo, plan.block_hi
    hit = (hi[..., 0] >= x0) & (lo[..., 0] < x1) & (hi[..., 1] >= y0) & (lo[..., 1] < y1)
    rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
    b = WARP_BLOCK_PX
    out = None if rows.size == 0 else (int(cols[0]) * b, int(rows[0]) * b, min(int(cols[-1] + 1) * b, plan.width),
                                       min(int(rows[-1] + 1) * b, plan.height))
    if len(plan.regions) >= 1024:
        plan.regions.clear()
    plan.regions[rect] = out
    return out


def warp_to_image(plan, rect, *images, dst=None, origin=None):
    """Resample pinhole renders of ``rect`` (x0, y0, x1, y1) into the labelled image.

    images: (h, w) arrays whose pixel (0, 0) is pinhole pixel ``origin`` (x, y; default the
    corner of ``rect``: arrays over ``rect``; (0, 0) with whole pinhole images). Returns (output
    rectangle or None, list of arrays over it): unchanged when the plan has no warp; otherwise
    ``cv2.remap`` with INTER_NEAREST on the plan's integer map (so every output value is one
    rendered value, never a blend), 0 where a pixel reads from outside the images (or from no
    pinhole pixel: map −1). Only the output pixels that can read from ``rect``
    (:func:`_output_region`, WARP_BLOCK_PX blocks) are computed. dst: optional labelled-image
    arrays, one per image, whose output rectangle receives the result in place (then returned
    as views).
    """
    if not plan.warped:
        return rect, list(images)
    import cv2
    out = _output_region(plan, rect)
    if out is None:
        return None, []
    ox0, oy0, ox1, oy1 = out
    origin = rect[:2] if origin is None else origin
    m = plan.map_xy[oy0:oy1, ox0:ox1]
    if origin[0] or origin[1]:
        m = cv2.subtract(m, (float(origin[0]), float(origin[1]), 0.0, 0.0))   # −1 stays outside
    targets = [None] * len(images) if dst is None else [d[oy0:oy1, ox0:ox1] for d in dst]
    res = [cv2.remap(im, m, None, cv2.INTER_NEAREST, dst=t, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
           for im, t in zip(images, targets)]
    return out, res


def _bbox(mask, origin):
    """(x, y, w, h) of the nonzero pixels of ``mask`` (bool or uint8, 2-D) placed at ``origin``
    (x0, y0), or −1s."""
    import cv2
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8) if mask.dtype == bool else mask)
    if w == 0:
        return (-1, -1, -1, -1)
    return (int(x + origin[0]), int(y + origin[1]), int(w), int(h))


def _box_union(a, b):
    """Union of two (x, y, w, h) boxes, either of which may be −1s (empty)."""
    if a[2] < 0:
        return tuple(b)
    if b[2] < 0:
        return tuple(a)
    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
    x1, y1 = max(a[0] + a[2], b[0] + b[2]), max(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0)


def _hull_points(V):
    """Vertices of the convex hull of V (n, 3): their projection bounds the silhouette exactly.
    Falls back to the 8 corners of the axis-aligned box for flat or degenerate meshes."""
    from scipy.spatial import ConvexHull, QhullError
    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        lo, hi = V.min(0), V.max(0)
        sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
        return np.where(sel, hi, lo)


def _overlaps(a, b):
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _intersect(a, b):
    return (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))


def _bounding(rects):
    """Bounding rectangle of a list of rectangles, or None for an empty list."""
    if not rects:
        return None
    return (min(r[0] for r in rects), min(r[1] for r in rects), max(r[2] for r in rects), max(r[3] for r in rects))


def _disjoint_groups(rects):
    """[(bounding rectangle, [object indices])] of the non-None ``rects``: rectangles that overlap
    share a group, and groups whose bounding rectangles overlap are merged, until no two
    bounding rectangles overlap."""
    groups = [(r, [k]) for k, r in enumerate(rects) if r is not None]
    merged = True
    while merged:
        merged = False
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                if _overlaps(groups[i][0], groups[j][0]):
                    groups[i] = (_bounding([groups[i][0], groups[j][0]]), groups[i][1] + groups[j][1])
                    del groups[j]
                    merged = True
                    break
            if merged:
                break
    return groups


def mesh_levels(V, F, max_levels=LOD_MAX_LEVELS, min_faces=LOD_MIN_FACES, samples=LOD_SAMPLES):
    """Levels of detail of one mesh, with their measured error.

    V (n, 3) float metres, F (m, 3) int: the mesh. Returns [(V_l (n_l, 3), F_l (m_l, 3),
    h_l metres)] for l = 1, 2, …: quadric edge-collapse decimation (open3d
    ``simplify_quadric_decimation``; Garland & Heckbert, SIGGRAPH 1997) of the full mesh to
    m / 2^l triangles, for as long as that keeps at least min_faces / 2 triangles (none when m <
    min_faces), at most ``max_levels``; a mesh that is closed (watertight with consistent winding,
    as the pyrender backend culls back faces of) keeps only closed levels, stopping at the first
    one that is not. h_l is the two-sided Hausdorff distance
    between level l and the full mesh, measured as the largest distance
    (``RaycastingScene.compute_distance``) from ``samples`` points sampled uniformly on either
    surface, and from all its vertices, to the other surface (a measurement from samples: it can
    miss a larger distance between them). Results are cached per mesh (by content) in the process.
    """
    return _levels_future(V, F, max_levels, min_faces, samples).result()


def _levels_future(V, F, max_levels=LOD_MAX_LEVELS, min_faces=LOD_MIN_FACES, samples=LOD_SAMPLES):
    """The Future of one mesh's levels (see :func:`_once`), started if it is not yet."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    key = ("levels", hashlib.sha1(V.tobytes() + F.tobytes()).hexdigest(), max_levels, min_faces, samples)
    return _once(key, _stored_mesh_levels, key, V, F, max_levels, min_faces, samples)


#: version of the stored levels of detail; a change of the method makes a new one
LOD_STORE_VERSION = 1


def lod_store() -> Path:
    """The folder that keeps measured levels of detail between runs: ``$AMBFPP_CACHE/lod`` when
    the variable is set, else ``~/.cache/ambfpp/lod``."""
    base = os.environ.get("AMBFPP_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "ambfpp") / "lod"


def _stored_mesh_levels(key, V, F, max_levels, min_faces, samples):
    """:func:`_mesh_levels`, kept on disk (:func:`lod_store`, one .npz per mesh content and
    parameters, written to a temporary file and renamed) so that the next process with the same
    mesh reads them instead of measuring them again (about 1 s for a 20 000-triangle mesh). A file
    that does not read is measured again and replaced; a folder that cannot be written is skipped."""
    path = lod_store() / f"{key[1]}-{max_levels}-{min_faces}-{samples}-v{LOD_STORE_VERSION}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            n = int(z["n"])
            return [(z[f"v{i}"], z[f"f{i}"].astype(np.int64), float(z[f"h{i}"])) for i in range(n)]
    except (OSError, KeyError, ValueError):
        pass
    levels = _mesh_levels(V, F, max_levels, min_faces, samples)
    arrays = {"n": np.array(len(levels))}
    for i, (Vl, Fl, h) in enumerate(levels):
        arrays.update({f"v{i}": Vl, f"f{i}": Fl, f"h{i}": np.array(h)})
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
    return levels


def _mesh_levels(V, F, max_levels, min_faces, samples):
    """The work of :func:`mesh_levels` (not cached)."""
    levels = []
    if len(F) >= min_faces and max_levels > 0:
        import open3d as o3d
        full = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
        full.remove_duplicated_vertices()
        closed = _closed(full)
        o3d.utility.random.seed(0)
        full_scene = _distance_scene(o3d, full)
        full_pts = _surface_points(full, samples)
        for level in range(1, max_levels + 1):
            target = len(F) >> level
            if target < min_faces // 2:
                break
            m = full.simplify_quadric_decimation(target)
            m.remove_unreferenced_vertices()
            if len(m.triangles) == 0 or (closed and not _closed(m)):
                break
            there = _distance_scene(o3d, m).compute_distance(o3d.core.Tensor(full_pts)).numpy().max()
            back = full_scene.compute_distance(o3d.core.Tensor(_surface_points(m, samples))).numpy().max()
            levels.append((np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int64),
                           float(max(there, back))))
    return levels


def _closed(mesh):
    """Whether an open3d mesh is watertight with consistently wound triangles (trimesh's edge test)."""
    import trimesh
    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False)
    return bool(len(tm.faces)) and tm.is_watertight and tm.is_winding_consistent


def _distance_scene(o3d, mesh):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)))
    return scene


def _surface_points(mesh, n):
    """float32 (n + vertices, 3): n points sampled uniformly on ``mesh`` and its vertices."""
    pts = np.asarray(mesh.sample_points_uniformly(n).points)
    return np.vstack([pts, np.asarray(mesh.vertices)]).astype(np.float32)


def _warp_mask(plan, rect, m):
    """A bool mask over pinhole ``rect`` warped to the labelled image: (output rect, bool mask),
    (rect, m) itself when nothing is warped, or (None, None)."""
    out, res = warp_to_image(plan, rect, m.view(np.uint8))
    return (out, res[0] > 0 if out is not None and plan.warped else m)


def _planes(z_ranges):
    """Near and far planes (m) around the z ranges [(z_min, z_max)] (1 % margins; 0.01, 1 for none)."""
    if not z_ranges:
        return 0.01, 1.0
    near = max(min(z[0] for z in z_ranges) * 0.99, 1e-4)
    return near, max(max(z[1] for z in z_ranges) * 1.01, near * 2)


def _rect_minus(a, b):
    """Rectangle ``a`` minus rectangle ``b``: a list of at most 4 disjoint rectangles."""
    if not _overlaps(a, b):
        return [a]
    x0, y0, x1, y1 = a
    bx0, by0, bx1, by1 = _intersect(a, b)
    parts = [(x0, y0, x1, by0), (x0, by1, x1, y1), (x0, by0, bx0, by1), (bx1, by0, x1, by1)]
    return [r for r in parts if r[0] < r[2] and r[1] < r[3]]


class LabelRenderer:
    """Renders :class:`FrameLabels` for frames of known object poses.

    meshes: list of N (V (n, 3) float metres, F (m, 3) int) in the object frames; ids: N mask
    ids (1…65535); names: N object names; keypoints: N dicts name → (3,) metres in the mesh
    frame (or None); backend: 'pyrender' or 'raycast'; roi: render each object only inside the
    rectangle of its projected convex hull (with ROI_MARGIN_PX), else over the whole image (the
    labels are the same; see the module docstring). passes: 'auto' (the pyrender backend: one
    pass per group of overlapping rectangles, each object redrawn only where an overlap needs
    it for the visible fractions; see :meth:`_draw_one_pass`) or 'per-object' (each object
    alone in its rectangle, composited on the CPU; the raycast backend always works this way).
    Both give the same labels (tested). lod_tolerance_px: levels of detail (pyrender backend only;
    see the module docstring), 0 = always the full meshes. reuse: an object whose pose, level of
    detail, rectangle and camera are bit-identical to the previous frame's is not drawn again:
    its render alone is kept (per object, the last one) and the frame is composited on the CPU
    (the per-object path; objects drawn alone use their own z range for the depth buffer, so a
    render alone depends on nothing else and reusing it is exact). One backend (and, for pyrender, one
    OpenGL context) is kept for all frames; call :meth:`close` (or use ``with``) when done.
    """

    def __init__(self, meshes, ids, names, keypoints=None, backend="pyrender", roi=True, passes="auto",
                 lod_tolerance_px=LOD_TOLERANCE_PX, reuse=True):
        from .backends import make_backend
        n = len(meshes)
        if n == 0:
            raise RenderError("no objects to render")
        if len(ids) != n or len(names) != n:
            raise RenderError(f"{n} meshes but {len(ids)} ids and {len(names)} names")
        ids = np.asarray(ids, dtype=np.int64)
        if np.any(ids < 1) or np.any(ids > 65535) or len(set(ids.tolist())) != n:
            raise RenderError(f"mask ids must be unique integers 1…65535, got {ids.tolist()}")
        self.meshes = []
        for name, (V, F) in zip(names, meshes):
            V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
            if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
                raise RenderError(f"object {name}: expected vertices (n, 3) and triangles (m, 3), "
                                  f"got {V.shape}, {F.shape}")
            if not np.all(np.isfinite(V)) or F.min() < 0 or F.max() >= len(V):
                raise RenderError(f"object {name}: NaN vertices or triangle indices outside 0…{len(V) - 1}")
            self.meshes.append((V, F))
        tol = float(lod_tolerance_px)
        if not math.isfinite(tol) or tol < 0:
            raise RenderError(f"lod_tolerance_px: expected a finite number ≥ 0, got {lod_tolerance_px!r}")
        self.lod_tolerance_px = tol if backend == "pyrender" else 0.0
        levels = [mesh_levels(V, F) if self.lod_tolerance_px > 0 else [] for V, F in self.meshes]
        #: per object, the measured Hausdorff distance (m) of each level of detail (level 0: 0)
        self.lod_error = [np.array([0.0] + [h for _, _, h in lv]) for lv in levels]
        # the hulls bound every level's silhouette and depth range
        self.hull = [_hull_points(np.vstack([V] + [Vl for Vl, _, _ in lv])) for (V, _), lv in zip(self.meshes, levels)]
        self.ids = ids.astype(np.uint16)
        self.names = tuple(str(s) for s in names)
        kps = keypoints or [{}] * n
        self.keypoint_names = tuple(f"{nm}.{k}" for nm, d in zip(self.names, kps) for k in d)
        self.keypoint_object = np.array([i for i, d in enumerate(kps) for _ in d], dtype=np.int64)
        self.keypoint_xyz = np.array([np.asarray(p, np.float64) for d in kps for p in d.values()]).reshape(-1, 3)
        self.roi = bool(roi)
        if passes not in PASSES:
            raise RenderError(f"passes: expected one of {', '.join(PASSES)}, got {passes!r}")
        self.backend_name = backend
        self.backend = make_backend(backend, self.meshes, [[(Vl, Fl) for Vl, Fl, _ in lv] for lv in levels])
        self.one_pass = passes == "auto" and hasattr(self.backend, "render_ids")
        self.reuse = bool(reuse)
        self._alone = {}                         # k → (key, depth of object k alone in its rectangle)
        self._last_key = [None] * n              # what the last frame drew each object with
        self._valid = {}                         # k → bytes of the last pose of k that passed check_transform
        self.last_levels = []                    # the levels of detail the last frame drew (per object)

    @classmethod
    def from_session(cls, session, backend="pyrender", roi=True, meshes=None, lod_tolerance_px=LOD_TOLERANCE_PX):
        """A renderer for the objects of a :class:`pipelines.session.Session` (meshes read with
        :func:`load_session_meshes`, unless ``meshes`` gives them already)."""
        if meshes is None:
            meshes = load_session_meshes(session)
        objs = list(session.objects.values())
        return cls(meshes, [o.id for o in objs], [o.name for o in objs], [o.keypoints for o in objs], backend, roi,
                   lod_tolerance_px=lod_tolerance_px)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """Free the backend (the OpenGL context)."""
        self.backend.close()

    def _object_rects(self, plan, T):
        """Per object: pinhole rectangle (x0, y0, x1, y1) covering its projected convex hull, with
        ROI_MARGIN_PX (None when it cannot be seen; the whole image when the hull reaches behind
        the camera), and the z range of the hull (None when absent); near and far planes."""
        fx, fy, cx, cy = plan.cam
        Wv, Hv = plan.size
        rects, zr = [], []
        for k in range(len(self.meshes)):
            if T[k] is None:
                rects.append(None)
                zr.append(None)
                continue
            p = self.hull[k] @ T[k][:3, :3].T + T[k][:3, 3]
            z = p[:, 2]
            zr.append((z.min(), z.max()))
            if z.max() <= 0:
                rects.append(None)
            elif not self.roi or z.min() <= 1e-6:
                rects.append((0, 0, Wv, Hv))
            else:
                u, v = fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy
                r = (max(math.floor(u.min()) - ROI_MARGIN_PX, 0), max(math.floor(v.min()) - ROI_MARGIN_PX, 0),
                     min(math.ceil(u.max()) + 1 + ROI_MARGIN_PX, Wv), min(math.ceil(v.max()) + 1 + ROI_MARGIN_PX, Hv))
                rects.append(r if r[0] < r[2] and r[1] < r[3] else None)
        near, far = _planes([z for z in zr if z is not None])
        return rects, zr, near, far

    def _canvas(self, plan):
        """Pinhole-image label (uint16 ids) and depth (float32) buffers of a warped plan, zero
        outside the rectangles ``self._dirty`` (those the last frame left labels in)."""
        key = tuple(plan.size)
        if getattr(self, "_canvas_key", None) != key:
            Wv, Hv = key
            self._canvas_key, self._dirty = key, []
            self._canvas_buf = (np.zeros((Hv, Wv), np.uint16), np.zeros((Hv, Wv), np.float32))
        return self._canvas_buf

    def _clean_canvas(self, keep):
        """Zero the canvas where the last frame left labels and none of the rectangles ``keep``
        (written this frame) lies; ``keep`` becomes the new ``self._dirty``."""
        lab_c, dep_c = self._canvas_buf
        for r in self._dirty:
            parts = [r]
            for q in keep:
                parts = [p for part in parts for p in _rect_minus(part, q)]
            for x0, y0, x1, y1 in parts:
                lab_c[y0:y1, x0:x1] = 0
                dep_c[y0:y1, x0:x1] = 0
        self._dirty = list(keep)

    def _levels(self, plan, zr):
        """Per object, its level of detail this frame: the coarsest whose measured error seen at
        the nearest z of the object's hull spans at most lod_tolerance_px
        (error · max(fx, fy) / z_min); 0 (the full mesh) when none does or z_min ≤ 0."""
        f = max(plan.cam[0], plan.cam[1])
        out = []
        for err, z in zip(self.lod_error, zr):
            ok = np.flatnonzero(err * f <= self.lod_tolerance_px * z[0]) if z is not None and z[0] > 0 else ()
            out.append(int(ok[-1]) if len(ok) else 0)
        return out

    def _draw(self, plan, T, rects, zr, levels, mask, depth):
        """Render each seen object alone inside its own rectangle, warp it to the labelled image
        (:func:`warp_to_image`; nearest-neighbour, so warping each object and then keeping the
        nearest equals warping the composite) and composite it there (nearest wins) into
        ``mask`` and ``depth`` (zero). Returns ``alone`` {k: (output rect, bool mask)}: for
        objects that a possibly nearer object's rectangle overlaps, the object's own silhouette
        over the output pixels that read from that overlap (elsewhere nothing can hide it, so
        its visible mask is its silhouette). Larger rectangles are drawn first: an object drawn
        where nothing is yet is copied, not compared. levels: per object, its level of detail."""
        drawn = sorted((k for k, r in enumerate(rects) if r is not None),
                       key=lambda k: -(rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1]))
        alone, done = {}, []
        for k in drawn:
            layer = self._render_alone(plan, k, T[k], rects[k], zr[k], levels[k])
            if layer is not None:
                (x0, y0, x1, y1), d, lab = layer
                cl, cd = mask[y0:y1, x0:x1], depth[y0:y1, x0:x1]
                if any(_overlaps(layer[0], o) for o in done):
                    closer = (d > 0) & ((cd == 0) | (d < cd))
                    np.copyto(cd, d, where=closer)
                    np.copyto(cl, lab, where=closer)
                else:                            # nothing drawn here yet (the image is zero)
                    cd[...] = d
                    cl[...] = lab
                done.append(layer[0])
            hide = _bounding([_intersect(rects[k], rects[j]) for j in drawn
                              if j != k and _overlaps(rects[k], rects[j]) and zr[j][0] < zr[k][1]])
            region = None if hide is None or layer is None else _output_region(plan, hide)
            if region is not None and _overlaps(region, layer[0]):
                ox0, oy0, ox1, oy1 = region = _intersect(region, layer[0])
                x0, y0 = layer[0][:2]
                alone[k] = (region, layer[1][oy0 - y0:oy1 - y0, ox0 - x0:ox1 - x0] > 0)
        return alone

    def _draw_key(self, plan, k, T, rect, level):
        """What the render of object k alone depends on: camera, pose (bytes), rectangle, level."""
        return (tuple(plan.cam), tuple(plan.size), plan.width, plan.height, T.tobytes(), tuple(rect), level)

    def _render_alone(self, plan, k, T, rect, z_range, level):
        """Object k alone in ``rect`` (near and far planes from its own z range), warped to the
        labelled image: (output rect, depth float32, ids uint16) over it, or None when no output
        pixel reads from ``rect``; the previous one (read-only) when :meth:`_draw_key` is
        unchanged and ``reuse`` is on."""
        key = self._draw_key(plan, k, T, rect, level)
        last = self._alone.get(k)
        if self.reuse and last is not None and last[0] == key:
            return last[1]
        near, far = _planes([z_range])
        d = self.backend.render(plan.cam, rect, k, T, near, far, level=level)
        out, res = warp_to_image(plan, rect, d)
        layer = None if out is None else (out, res[0], (res[0] > 0).astype(np.uint16) * self.ids[k])
        if self.reuse:
            self._alone[k] = (key, layer)
        return layer

    def _draw_one_pass(self, plan, T, rects, zr, near, far, lab_c, dep_c, levels):
        """Render the seen objects group by group, one pass each, into the pinhole canvas
        ``lab_c``, ``dep_c`` (the labelled image when nothing is warped). Returns (the group
        rectangles, ``alone`` as :meth:`_draw` returns it: silhouettes warped to the image).

        Rectangles that overlap are joined into groups, and groups whose bounding rectangles
        overlap are joined too, so the group rectangles are disjoint. Each group is drawn in one
        pass (:meth:`PyrenderBackend.render_ids`, nearest wins by the depth test) straight into
        the canvas, farthest first (by the near end of each object's z range), so that an object
        hidden by one drawn after it has already marked those pixels with its silhouette bit.
        An object k that a nearer object's rectangle overlaps gets, as before, its silhouette
        inside that overlap (``alone``); for it to be complete, k is drawn a second time (behind
        the final surface) only where a rectangle of an object drawn before k and possibly nearer
        overlaps its own. Objects past the stencil's bits are rendered alone there instead."""
        from .backends import STENCIL_BITS
        groups = _disjoint_groups(rects)
        alone = {}
        for box, ks in groups:
            ks = sorted(ks, key=lambda k: -zr[k][0])
            hide, redraw = {}, []
            for i, k in enumerate(ks):
                hiders = [j for j in ks if j != k and _overlaps(rects[k], rects[j]) and zr[j][0] < zr[k][1]]
                region = _bounding([_intersect(rects[k], rects[j]) for j in hiders])
                if region is None:
                    continue
                hide[k] = region
                earlier = _bounding([_intersect(rects[k], rects[j]) for j in hiders if j in ks[:i]])
                if earlier is not None and k < STENCIL_BITS:
                    redraw.append((k, T[k], earlier))
            hide_rect = _bounding([r for k, r in hide.items() if k < STENCIL_BITS])
            x0, y0, x1, y1 = box
            bits = self.backend.render_ids(plan.cam, plan.size, box, [(k, T[k], self.ids[k]) for k in ks], near, far,
                                           dep_c[y0:y1, x0:x1], lab_c[y0:y1, x0:x1], redraw, hide_rect, levels)
            for k, (hx0, hy0, hx1, hy1) in hide.items():
                if k < STENCIL_BITS:
                    sub = bits[hy0 - hide_rect[1]:hy1 - hide_rect[1], hx0 - hide_rect[0]:hx1 - hide_rect[0]]
                    alone[k] = (hide[k], (sub & np.uint8(1 << k)) != 0)
                else:                                # drawn alone, after the group was read back
                    alone[k] = (hide[k], self.backend.render(plan.cam, hide[k], k, T[k], near, far, levels[k]) > 0)
        return [box for box, _ in groups], {k: _warp_mask(plan, r, m) for k, (r, m) in alone.items()}

    @staticmethod
    def _to_image(plan, boxes, lab_c, dep_c, mask, depth):
        """Warp the canvas into the labelled image's mask and depth, over the output pixels that
        read from the rectangles ``boxes`` (the canvas is zero elsewhere, so output regions that
        overlap get the same values from either rectangle)."""
        for g in boxes:
            warp_to_image(plan, g, lab_c, dep_c, dst=(mask, depth), origin=(0, 0))

    def render(self, plan, T_cam_obj, camera="", frame=-1, time=float("nan")):
        """Labels of one frame.

        plan: the camera's :class:`CameraPlan`; T_cam_obj: (N, 4, 4) poses in the session's
        camera frame, metres, NaN (any entry) for an absent object; camera, frame, time are
        copied into the result. Returns :class:`FrameLabels`.
        """
        import cv2
        N = len(self.meshes)
        T_cam_obj = np.asarray(T_cam_obj, dtype=np.float64)
        if T_cam_obj.shape != (N, 4, 4):
            raise RenderError(f"expected poses ({N}, 4, 4), got {T_cam_obj.shape}")
        present = np.all(np.isfinite(T_cam_obj), axis=(1, 2))
        Rimg = np.eye(4)
        Rimg[:3, :3] = plan.R
        T_img = np.full((N, 4, 4), np.nan)
        T = [None] * N
        for k in np.flatnonzero(present):
            if self._valid.get(k) != T_cam_obj[k].tobytes():     # checked already when unchanged
                check_transform(T_cam_obj[k], name=f"T_cam_{self.names[k]} (frame {frame})")
                self._valid[k] = T_cam_obj[k].tobytes()
            T_img[k] = Rimg @ T_cam_obj[k]
            T[k] = T_img[k]
        W, H = plan.width, plan.height
        mask = np.zeros((H, W), np.uint16)
        depth = np.zeros((H, W), np.float32)
        px_visib, px_all = np.zeros(N, np.int64), np.zeros(N, np.int64)
        bbox_visib, bbox_obj = np.full((N, 4), -1, np.int32), np.full((N, 4), -1, np.int32)
        rects, zr, near, far = self._object_rects(plan, T)
        levels = self.last_levels = self._levels(plan, zr)     # kept for inspection
        keys = [None if r is None else self._draw_key(plan, k, T[k], r, levels[k]) for k, r in enumerate(rects)]
        # an object drawn as in the last frame: render the frame object by object, reusing its render
        again = self.reuse and any(a is not None and a == b for a, b in zip(keys, self._last_key))
        self._last_key = keys
        one_pass = self.one_pass and not again
        alone = {}
        seen = any(r is not None for r in rects)
        if seen and not one_pass:                # each object alone, composited in the image
            alone = self._draw(plan, T, rects, zr, levels, mask, depth)
        elif seen and not plan.warped:           # the labelled image is the pinhole image
            _, alone = self._draw_one_pass(plan, T, rects, zr, near, far, mask, depth, levels)
        elif seen:
            lab_c, dep_c = self._canvas(plan)
            try:
                groups, alone = self._draw_one_pass(plan, T, rects, zr, near, far, lab_c, dep_c, levels)
            except BaseException:
                lab_c[...], dep_c[...], self._dirty = 0, 0, []
                raise
            self._clean_canvas(groups)           # the read back cleared the pixels of its groups
            self._to_image(plan, groups, lab_c, dep_c, mask, depth)
        for k, r in enumerate(rects):            # statistics on the labelled image
            if r is None:
                continue
            out = _output_region(plan, r)
            if out is not None:
                vis = cv2.compare(mask[out[1]:out[3], out[0]:out[2]], int(self.ids[k]), cv2.CMP_EQ)
                px_visib[k] = cv2.countNonZero(vis)
                bbox_visib[k] = _bbox(vis, out[:2])
            px_all[k], bbox_obj[k] = px_visib[k], bbox_visib[k]
            if k in alone:                       # add the hidden pixels of the object alone
                ro, m = alone[k]
                if ro is not None:
                    hidden = m & (mask[ro[1]:ro[3], ro[0]:ro[2]] != self.ids[k])
                    n_hidden = np.count_nonzero(hidden)
                    if n_hidden:
                        px_all[k] += n_hidden
                        bbox_obj[k] = _box_union(bbox_obj[k], _bbox(hidden, ro[:2]))
        visib = np.where(px_all > 0, px_visib / np.maximum(px_all, 1), 0.0)
        kp, kz, kvis = self._keypoints(plan, T_img, present, depth)
        return FrameLabels(camera, int(frame), float(time), W, H, plan.K.copy(), plan.dist.copy(), self.names,
                           self.ids.copy(), mask, depth, present, T_img, px_visib, px_all, visib, bbox_visib,
                           bbox_obj, self.keypoint_names, self.keypoint_object.copy(), kp, kz, kvis)

    def _keypoints(self, plan, T_img, present, depth):
        """Projected keypoints (M, 2), their z (M,), visibility (M,); see :mod:`pipelines.render`."""
        M = len(self.keypoint_names)
        uv, z, vis = np.full((M, 2), np.nan), np.full(M, np.nan), np.zeros(M, bool)
        if M == 0:
            return uv, z, vis
        import cv2
        for i, (k, p) in enumerate(zip(self.keypoint_object, self.keypoint_xyz)):
            if not present[k]:
                continue
            pc = T_img[k][:3, :3] @ p + T_img[k][:3, 3]
            z[i] = pc[2]
            if pc[2] <= 0:
                continue
            q, _ = cv2.projectPoints(pc.reshape(1, 3), np.zeros(3), np.zeros(3), plan.K, plan.dist)
            uv[i] = q.reshape(2)
            c, r = int(np.rint(uv[i, 0])), int(np.rint(uv[i, 1]))
            if 0 <= c < plan.width and 0 <= r < plan.height:
                d = depth[r, c]
                vis[i] = bool(d == 0 or d >= pc[2] - KEYPOINT_DEPTH_TOLERANCE_M)
        return uv, z, vis


def load_session_meshes(session):
    """[(V (n, 3) metres, F (m, 3))] of the session's objects, in its order, read with
    :func:`pipelines.io.mesh.load_mesh` in the session's units (a bad mesh raises
    FileFormatError naming it)."""
    from ..io import UNIT_SCALE
    from ..io.mesh import load_mesh
    meshes = []
    for obj in session.objects.values():
        units = next((u for u, s in UNIT_SCALE.items() if s == obj.scale), None)
        if units is None:
            raise RenderError(f"object {obj.name}: unknown mesh scale {obj.scale}")
        m = load_mesh(obj.mesh, units)
        meshes.append((np.asarray(m.vertices), np.asarray(m.triangles)))
    return meshes


def _mesh_key(session):
    """What the loaded meshes of a session depend on: each object's mesh file (path, size, mtime)
    and scale."""
    key = []
    for obj in session.objects.values():
        try:
            st = os.stat(obj.mesh)
            stamp = (st.st_size, st.st_mtime_ns)
        except OSError:
            stamp = None
        key.append((obj.name, os.fspath(obj.mesh), obj.scale, stamp))
    return tuple(key)


def camera_keys(session, camera_key=None):
    """The cameras to label: every camera of the session (None) or ``camera_key``, which must be
    one of them (RenderError otherwise)."""
    keys = list(session.cameras) if camera_key is None else [camera_key]
    for key in keys:
        if key not in session.cameras:
            raise RenderError(f"no camera {key!r} in session {session.name} (cameras: {', '.join(session.cameras)})")
    return keys


def check_inputs(session, cameras=None):
    """Check what labels of ``session`` are made from and aligned to, before anything is rendered
    or written: the frame images of ``cameras`` (a camera key, a list of them, or None for all;
    :func:`pipelines.render.frames.check_frame_images`) and the meshes, which are returned
    (:func:`load_session_meshes`). Raises an AmbfppError (FileFormatError naming the file) for
    the first bad one."""
    from .frames import check_frame_images
    if cameras is None or isinstance(cameras, str):
        keys = camera_keys(session, cameras)
    else:
        keys = [k for c in cameras for k in camera_keys(session, c)]
    check_frame_images(session, keys)
    return load_session_meshes(session)


def _as_session(session):
    if isinstance(session, (str, bytes)) or hasattr(session, "__fspath__"):
        from ..io import read_session
        return read_session(session)
    return session


def render_session(session, camera_key=None, backend="pyrender", roi=True, progress=True, meshes=None,
                   lod_tolerance_px=LOD_TOLERANCE_PX):
    """Render the labels of every frame of a session.

    session: :class:`pipelines.session.Session` or the path of ``session.yaml`` (or its folder);
    camera_key: one camera key, or None for every camera in the session's order; backend:
    'pyrender' (OSMesa) or 'raycast' (open3d); roi: render only the rectangle covering the
    present objects (same labels, faster); progress: a tqdm bar on stderr.
    Yields ``(camera_key, frame_index, FrameLabels)`` frame by frame, cameras in turn. Frame
    images are not read. One renderer serves all frames and is closed when the iteration ends.
    meshes: the objects' meshes already read by :func:`load_session_meshes` (or
    :func:`check_inputs`), else they are read here. lod_tolerance_px: see :class:`LabelRenderer`.
    """
    session = _as_session(session)
    keys = camera_keys(session, camera_key)
    from tqdm import tqdm
    total = sum(len(session.cameras[k]) for k in keys)
    prefetch_camera_plans(session, keys)                # in the background while the renderer starts
    renderer = LabelRenderer.from_session(session, backend, roi, meshes, lod_tolerance_px)
    names = list(session.objects)
    try:
        with tqdm(total=total, disable=not progress, file=sys.stderr, unit="frame", desc="render") as bar:
            for key in keys:
                cam = session.cameras[key]
                plan = cached_camera_plan(cam.model, cam.rectified).result()
                poses = np.stack([cam.poses[n] for n in names], axis=1)            # (F, N, 4, 4)
                for i in range(len(cam)):
                    labels = renderer.render(plan, poses[i], key, i, float(cam.times[i]))
                    bar.update(1)
                    yield key, i, labels
    finally:
        renderer.close()


class SessionLabels:
    """A labels source for the packager (:func:`pipelines.dataset.package_session`): called with
    ``(session, camera_key)`` it yields ``(camera_key, frame_index, FrameLabels)`` for every frame
    of that camera, rendered by :func:`render_session` with ``backend`` (no progress bar).
    ``labels_source`` (the backend name, and with pyrender levels of detail their tolerance, e.g.
    ``"pyrender lod 0.25px"``) is what the training set records, and what ``--resume`` compares.
    The packager takes labels this way, and never imports the renderer itself."""

    def __init__(self, backend: str = "pyrender", roi: bool = True, lod_tolerance_px: float = LOD_TOLERANCE_PX):
        self.backend, self.roi = str(backend), bool(roi)
        self.lod_tolerance_px = float(lod_tolerance_px) if self.backend == "pyrender" else 0.0
        self.labels_source = self.backend + (f" lod {self.lod_tolerance_px:g}px" if self.lod_tolerance_px > 0 else "")
        self._meshes = None                 # (mesh key, meshes) read by check()

    def check(self, session, camera_keys=None):
        """Check the session's inputs before the packager writes anything (:func:`check_inputs`:
        every frame image of ``camera_keys`` (None: all cameras) and the meshes); the meshes
        read are kept for the calls that follow."""
        meshes = check_inputs(session, camera_keys)
        self._meshes = (_mesh_key(session), meshes)
        prefetch_camera_plans(session, camera_keys)     # set-up work starts now, in the background
        if self.lod_tolerance_px > 0:
            for V, F in meshes:
                _levels_future(V, F)

    def __getstate__(self):
        """Pickled without the meshes read by :meth:`check` (a worker reads its own)."""
        state = dict(self.__dict__)
        state["_meshes"] = None
        return state

    def __call__(self, session, camera_key: str):
        meshes = self._meshes[1] if self._meshes and self._meshes[0] == _mesh_key(session) else None
        return render_session(session, camera_key=camera_key, backend=self.backend, roi=self.roi, progress=False,
                              meshes=meshes, lod_tolerance_px=self.lod_tolerance_px)

    def __repr__(self):
        return f"SessionLabels({self.backend!r}, roi={self.roi}, lod_tolerance_px={self.lod_tolerance_px:g})"


def session_labels(backend: str = "pyrender", roi: bool = True,
                   lod_tolerance_px: float = LOD_TOLERANCE_PX) -> SessionLabels:
    """The labels source of :func:`pipelines.dataset.package_session` that renders with
    ``backend`` ('pyrender' or 'raycast'), pyrender with levels of detail within
    ``lod_tolerance_px`` (0: full meshes); see :class:`SessionLabels`."""
    from .backends import BACKENDS
    if backend not in BACKENDS:
        raise RenderError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    tol = float(lod_tolerance_px)
    if not math.isfinite(tol) or tol < 0:
        raise RenderError(f"lod_tolerance_px: expected a finite number ≥ 0, got {lod_tolerance_px!r}")
    return SessionLabels(backend, roi, tol)
