"""Per-frame labels of a session (fields in :mod:`pipelines.render`): camera plans (how a
CameraModel's image is rendered), the region-of-interest renderer and the session iterator.

Per frame, each present object is rendered alone (depth only) inside the pixel rectangle of
its projected convex hull (plus ROI_MARGIN_PX) and composited, nearest wins, into a pinhole
canvas; the canvas is then warped to the labelled image (distorted cameras) or copied. The
object rendered alone is what BOP's visib_fract divides by (Hodaň et al., "BOP: Benchmark for
6D Object Pose Estimation", ECCV 2018): px_all adds to the visible pixels those of the object
alone that the final mask gives to another object, looked at only where a nearer object's
rectangle overlaps (elsewhere nothing can hide it). Rendering a rectangle or the whole image
gives the same pixels (tested), so ``roi=False`` only costs time.
"""

import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np

from ..errors import RenderError
from ..geometry import check_transform

#: pixels added around the rectangle of each object's projected convex hull before it is rendered
ROI_MARGIN_PX = 2
#: a keypoint is hidden when the rendered surface at its pixel is nearer by more than this (m)
KEYPOINT_DEPTH_TOLERANCE_M = 2e-3
#: output blocks (px) of the lookup that finds which distorted pixels a render rectangle feeds
WARP_BLOCK_PX = 16
#: an undistorted pixel whose re-distortion misses its pixel by more than this is left unlabelled
UNDISTORT_TOLERANCE_PX = 1e-3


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
    map_x, map_y (H, W) float32: for each labelled pixel the integer pinhole pixel it takes its
    label from (−1: none), or None when the pinhole image is the labelled image; block_lo,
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
    map_x: np.ndarray = None
    map_y: np.ndarray = None
    block_lo: np.ndarray = None
    block_hi: np.ndarray = None

    @property
    def warped(self):
        return self.map_x is not None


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
    map_x = np.where(ok, np.rint(px - ox), -1).astype(np.float32).reshape(H, W)
    map_y = np.where(ok, np.rint(py - oy), -1).astype(np.float32).reshape(H, W)
    lo, hi = _block_ranges(map_x, map_y, ok.reshape(H, W))
    return CameraPlan(W, H, K.copy(), dist.copy(), np.eye(3), (fx, fy, cx - ox, cy - oy), (Wv, Hv),
                      map_x, map_y, lo, hi)


def _block_ranges(map_x, map_y, ok):
    """Per WARP_BLOCK_PX block of output pixels, min and max of the (valid) source coordinates."""
    H, W = map_x.shape
    b = WARP_BLOCK_PX
    Bh, Bw = -(-H // b), -(-W // b)
    lo = np.full((Bh * b, Bw * b, 2), np.inf, np.float32)
    hi = np.full((Bh * b, Bw * b, 2), -np.inf, np.float32)
    both = np.stack([map_x, map_y], axis=-1)
    lo[:H, :W] = np.where(ok[..., None], both, np.inf)
    hi[:H, :W] = np.where(ok[..., None], both, -np.inf)
    lo = lo.reshape(Bh, b, Bw, b, 2).min(axis=(1, 3))
    hi = hi.reshape(Bh, b, Bw, b, 2).max(axis=(1, 3))
    return lo, hi


def _output_region(plan, rect):
    """Output pixel rectangle (x0, y0, x1, y1) whose pixels may read from pinhole ``rect``, or None."""
    if not plan.warped:
        return rect
    x0, y0, x1, y1 = rect
    lo, hi = plan.block_lo, plan.block_hi
    hit = (hi[..., 0] >= x0) & (lo[..., 0] < x1) & (hi[..., 1] >= y0) & (lo[..., 1] < y1)
    rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
    if rows.size == 0:
        return None
    b = WARP_BLOCK_PX
    return (int(cols[0]) * b, int(rows[0]) * b,
            min(int(cols[-1] + 1) * b, plan.width), min(int(rows[-1] + 1) * b, plan.height))


def warp_to_image(plan, rect, *images):
    """Resample pinhole renders of ``rect`` (x0, y0, x1, y1) into the labelled image.

    images: (h, w) arrays over ``rect``. Returns (output rectangle or None, list of arrays over
    it): unchanged when the plan has no warp; otherwise ``cv2.remap`` with INTER_NEAREST on the
    plan's integer maps (so every output value is one rendered value, never a blend), 0 where a
    pixel reads from outside ``rect``.
    """
    if not plan.warped:
        return rect, list(images)
    import cv2
    out = _output_region(plan, rect)
    if out is None:
        return None, []
    ox0, oy0, ox1, oy1 = out
    mx = plan.map_x[oy0:oy1, ox0:ox1] - np.float32(rect[0])
    my = plan.map_y[oy0:oy1, ox0:ox1] - np.float32(rect[1])
    bad = plan.map_x[oy0:oy1, ox0:ox1] < 0
    mx[bad] = -1e6
    res = [cv2.remap(im, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
           for im in images]
    return out, res


def _bbox(mask, origin):
    """(x, y, w, h) of the True pixels of ``mask`` placed at ``origin`` (x0, y0), or −1s."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return (-1, -1, -1, -1)
    return (int(cols[0] + origin[0]), int(rows[0] + origin[1]),
            int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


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


class LabelRenderer:
    """Renders :class:`FrameLabels` for frames of known object poses.

    meshes: list of N (V (n, 3) float metres, F (m, 3) int) in the object frames; ids: N mask
    ids (1…65535); names: N object names; keypoints: N dicts name → (3,) metres in the mesh
    frame (or None); backend: 'pyrender' or 'raycast'; roi: render each object only inside the
    rectangle of its projected convex hull (with ROI_MARGIN_PX), else over the whole image (the
    labels are the same; see the module docstring). One backend (and, for pyrender, one OpenGL
    context) is kept for all frames; call :meth:`close` (or use ``with``) when done.
    """

    def __init__(self, meshes, ids, names, keypoints=None, backend="pyrender", roi=True):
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
        self.hull = [_hull_points(V) for V, _ in self.meshes]
        self.ids = ids.astype(np.uint16)
        self.names = tuple(str(s) for s in names)
        kps = keypoints or [{}] * n
        self.keypoint_names = tuple(f"{nm}.{k}" for nm, d in zip(self.names, kps) for k in d)
        self.keypoint_object = np.array([i for i, d in enumerate(kps) for _ in d], dtype=np.int64)
        self.keypoint_xyz = np.array([np.asarray(p, np.float64) for d in kps for p in d.values()]).reshape(-1, 3)
        self.roi = bool(roi)
        self.backend_name = backend
        self.backend = make_backend(backend, self.meshes)

    @classmethod
    def from_session(cls, session, backend="pyrender", roi=True, meshes=None):
        """A renderer for the objects of a :class:`pipelines.session.Session` (meshes read with
        :func:`load_session_meshes`, unless ``meshes`` gives them already)."""
        if meshes is None:
            meshes = load_session_meshes(session)
        objs = list(session.objects.values())
        return cls(meshes, [o.id for o in objs], [o.name for o in objs], [o.keypoints for o in objs], backend, roi)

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
        seen = [z for z in zr if z is not None]
        near = max(min(z[0] for z in seen) * 0.99, 1e-4) if seen else 0.01
        far = max(max(z[1] for z in seen) * 1.01, near * 2) if seen else 1.0
        return rects, zr, near, far

    def _canvas(self, plan):
        """Pinhole-image label (uint16 ids) and depth (float32) buffers of a warped plan, kept
        zero between frames."""
        key = tuple(plan.size)
        if getattr(self, "_canvas_key", None) != key:
            Wv, Hv = key
            self._canvas_key = key
            self._canvas_buf = (np.zeros((Hv, Wv), np.uint16), np.zeros((Hv, Wv), np.float32))
        return self._canvas_buf

    def _draw(self, plan, T, rects, zr, near, far, lab_c, dep_c):
        """Render each seen object alone inside its own rectangle and composite it (nearest
        wins) into the pinhole canvas. Returns (groups [rect covering overlapping rectangles],
        alone {k: (rect, bool mask)}) where ``alone`` holds, for objects that a nearer object's
        rectangle overlaps, the object's own silhouette inside that overlap (elsewhere nothing
        can hide it, so its visible mask is its silhouette). lab_c, dep_c: the zeroed canvas
        (the labelled image itself when nothing is warped). Larger rectangles are drawn first:
        an object drawn where nothing is yet is copied, not compared."""
        drawn = sorted((k for k, r in enumerate(rects) if r is not None),
                       key=lambda k: -(rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1]))
        root = {k: k for k in drawn}

        def find(k):
            while root[k] != k:
                k = root[k]
            return k
        for i, a in enumerate(drawn):
            for b in drawn[i + 1:]:
                if _overlaps(rects[a], rects[b]):
                    root[find(a)] = find(b)
        groups = {}
        for k in drawn:
            groups.setdefault(find(k), []).append(k)
        alone = {}
        for i, k in enumerate(drawn):
            x0, y0, x1, y1 = rects[k]
            d = self.backend.render(plan.cam, rects[k], k, T[k], near, far)
            cl, cd = lab_c[y0:y1, x0:x1], dep_c[y0:y1, x0:x1]
            hit = d > 0
            if any(_overlaps(rects[k], rects[j]) for j in drawn[:i]):
                closer = hit & ((cd == 0) | (d < cd))
                np.copyto(cd, d, where=closer)
                np.copyto(cl, self.ids[k], where=closer)
            else:                                # nothing drawn here yet (the canvas is zero)
                cd[...] = d
                np.multiply(hit, self.ids[k], out=cl)
            hide = _bounding([_intersect(rects[k], rects[j]) for j in drawn
                              if j != k and _overlaps(rects[k], rects[j]) and zr[j][0] < zr[k][1]])
            if hide is not None:
                hx0, hy0, hx1, hy1 = hide
                alone[k] = (hide, d[hy0 - y0:hy1 - y0, hx0 - x0:hx1 - x0] > 0)
        return [_bounding([rects[k] for k in ks]) for ks in groups.values()], alone

    @staticmethod
    def _to_image(plan, groups, lab_c, dep_c, mask, depth):
        """Copy (or warp) the canvas rectangles ``groups`` into the labelled image's mask and depth."""
        for g in groups:
            gx0, gy0, gx1, gy1 = g
            out, res = warp_to_image(plan, g, lab_c[gy0:gy1, gx0:gx1], dep_c[gy0:gy1, gx0:gx1])
            if out is None:
                continue
            x0, y0, x1, y1 = out
            if len(groups) == 1:
                mask[y0:y1, x0:x1], depth[y0:y1, x0:x1] = res
            else:                                # group rectangles may share pixels: paste objects only
                sel = res[0] > 0
                mask[y0:y1, x0:x1][sel] = res[0][sel]
                depth[y0:y1, x0:x1][sel] = res[1][sel]

    def render(self, plan, T_cam_obj, camera="", frame=-1, time=float("nan")):
        """Labels of one frame.

        plan: the camera's :class:`CameraPlan`; T_cam_obj: (N, 4, 4) poses in the session's
        camera frame, metres, NaN (any entry) for an absent object; camera, frame, time are
        copied into the result. Returns :class:`FrameLabels`.
        """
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
            check_transform(T_cam_obj[k], name=f"T_cam_{self.names[k]} (frame {frame})")
            T_img[k] = Rimg @ T_cam_obj[k]
            T[k] = T_img[k]
        W, H = plan.width, plan.height
        mask = np.zeros((H, W), np.uint16)
        depth = np.zeros((H, W), np.float32)
        px_visib, px_all = np.zeros(N, np.int64), np.zeros(N, np.int64)
        bbox_visib, bbox_obj = np.full((N, 4), -1, np.int32), np.full((N, 4), -1, np.int32)
        rects, zr, near, far = self._object_rects(plan, T)
        groups, alone = [], {}
        if not plan.warped:                      # the labelled image is the pinhole image
            if any(r is not None for r in rects):
                groups, alone = self._draw(plan, T, rects, zr, near, far, mask, depth)
        else:
            lab_c, dep_c = self._canvas(plan)
            try:
                if any(r is not None for r in rects):
                    groups, alone = self._draw(plan, T, rects, zr, near, far, lab_c, dep_c)
                self._to_image(plan, groups, lab_c, dep_c, mask, depth)
            finally:                             # leave the canvas zero for the next frame
                for r in rects:
                    if r is not None:
                        lab_c[r[1]:r[3], r[0]:r[2]] = 0
                        dep_c[r[1]:r[3], r[0]:r[2]] = 0
        for k, r in enumerate(rects):            # statistics on the labelled image
            if r is None:
                continue
            out = _output_region(plan, r)
            vis = None
            if out is not None:
                vis = mask[out[1]:out[3], out[0]:out[2]] == self.ids[k]
                px_visib[k] = np.count_nonzero(vis)
                bbox_visib[k] = _bbox(vis, out[:2])
            px_all[k], bbox_obj[k] = px_visib[k], bbox_visib[k]
            if k in alone:                       # add the hidden pixels of the object alone
                ar, m = alone[k]
                ro, res = warp_to_image(plan, ar, m.view(np.uint8))
                if ro is not None:
                    hidden = (res[0] > 0) & (mask[ro[1]:ro[3], ro[0]:ro[2]] != self.ids[k])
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


def render_session(session, camera_key=None, backend="pyrender", roi=True, progress=True, meshes=None):
    """Render the labels of every frame of a session.

    session: :class:`pipelines.session.Session` or the path of ``session.yaml`` (or its folder);
    camera_key: one camera key, or None for every camera in the session's order; backend:
    'pyrender' (OSMesa) or 'raycast' (open3d); roi: render only the rectangle covering the
    present objects (same labels, faster); progress: a tqdm bar on stderr.
    Yields ``(camera_key, frame_index, FrameLabels)`` frame by frame, cameras in turn. Frame
    images are not read. One renderer serves all frames and is closed when the iteration ends.
    meshes: the objects' meshes already read by :func:`load_session_meshes` (or
    :func:`check_inputs`), else they are read here.
    """
    session = _as_session(session)
    keys = camera_keys(session, camera_key)
    from tqdm import tqdm
    total = sum(len(session.cameras[k]) for k in keys)
    renderer = LabelRenderer.from_session(session, backend, roi, meshes)
    names = list(session.objects)
    try:
        with tqdm(total=total, disable=not progress, file=sys.stderr, unit="frame", desc="render") as bar:
            for key in keys:
                cam = session.cameras[key]
                plan = camera_plan(cam.model, cam.rectified)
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
    ``labels_source`` (the backend name) is what the training set records, and what ``--resume``
    compares. The packager takes labels this way, and never imports the renderer itself."""

    def __init__(self, backend: str = "pyrender", roi: bool = True):
        self.backend, self.roi = str(backend), bool(roi)
        self.labels_source = self.backend
        self._meshes = None                 # (mesh key, meshes) read by check()

    def check(self, session, camera_keys=None):
        """Check the session's inputs before the packager writes anything (:func:`check_inputs`:
        every frame image of ``camera_keys`` (None: all cameras) and the meshes); the meshes
        read are kept for the calls that follow."""
        self._meshes = (_mesh_key(session), check_inputs(session, camera_keys))

    def __call__(self, session, camera_key: str):
        meshes = self._meshes[1] if self._meshes and self._meshes[0] == _mesh_key(session) else None
        return render_session(session, camera_key=camera_key, backend=self.backend, roi=self.roi, progress=False,
                              meshes=meshes)

    def __repr__(self):
        return f"SessionLabels({self.backend!r}, roi={self.roi})"


def session_labels(backend: str = "pyrender", roi: bool = True) -> SessionLabels:
    """The labels source of :func:`pipelines.dataset.package_session` that renders with
    ``backend`` ('pyrender' or 'raycast'); see :class:`SessionLabels`."""
    from .backends import BACKENDS
    if backend not in BACKENDS:
        raise RenderError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    return SessionLabels(backend, roi)
