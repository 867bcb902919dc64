"""Label renderer accuracy: masks against cv2.projectPoints (pinhole, rectified and distorted
cameras), sphere centroids against the exact centre of the projected conic, the two backends
against each other, visible fractions against an independent pixel count, ROI against full frame."""

import math

import cv2
import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.errors import GeometryError, RenderError
from pipelines.io import CameraModel
from pipelines.render import LabelRenderer
from pipelines.render.labels import camera_plan

from session_support import drill_mesh_mm, phantom_mesh_mm

BACKENDS = ["pyrender", "raycast"]
# non-centred principal point, fx != fy
K_PIN = np.array([[610.0, 0.0, 347.3], [0.0, 575.0, 219.6], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def vf(mesh, scale=1e-3):
    return np.asarray(mesh.vertices) * scale, np.asarray(mesh.triangles)


def fine_drill():
    """The toy drill (r 6 mm, 100 mm body, 15 mm cone) cut into short triangles (≤ ~2 mm), so
    that straight triangle edges follow a distorted projection closely."""
    import open3d as o3d
    body = o3d.geometry.TriangleMesh.create_cylinder(radius=6.0, height=100.0, resolution=48, split=60)
    body.translate((0, 0, 50.0))
    tip = o3d.geometry.TriangleMesh.create_cone(radius=6.0, height=15.0, resolution=48, split=8)
    tip.translate((0, 0, 100.0))
    return vf(body + tip)


@pytest.fixture(scope="module")
def drill_phantom():
    return [vf(drill_mesh_mm()), vf(phantom_mesh_mm())]


@pytest.fixture(scope="module", params=BACKENDS)
def pair_renderer(request, drill_phantom):
    r = LabelRenderer(drill_phantom, [1, 2], ["drill", "phantom"], [{"tip": [0, 0, 0.115]}, {}], request.param)
    yield r
    r.close()


def pinhole_plan(K=K_PIN, dist=(0, 0, 0, 0, 0), size=SIZE):
    return camera_plan(CameraModel(K, np.asarray(dist, float), *size))


def project(V_cam, K, dist):
    uv, _ = cv2.projectPoints(V_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(dist, float))
    return uv.reshape(-1, 2)


def transform(T, V):
    return V @ T[:3, :3].T + T[:3, 3]


def silhouette_disagreement(mask, uv, F, s=9):
    """Compare a mask with the exact silhouette: the union of the projected triangles ``uv[F]``
    filled at s× resolution (s odd, so that pixel centre (u, v) is hi-res pixel (s u + s//2,
    s v + s//2)). Returns (number of pixels whose label differs from "centre inside the
    silhouette", the largest distance (px) from such a pixel centre to the silhouette edge)."""
    x0, y0 = max(math.floor(uv[:, 0].min()) - 4, 0), max(math.floor(uv[:, 1].min()) - 4, 0)
    x1, y1 = min(math.ceil(uv[:, 0].max()) + 5, mask.shape[1]), min(math.ceil(uv[:, 1].max()) + 5, mask.shape[0])
    hi = np.zeros(((y1 - y0) * s, (x1 - x0) * s), np.uint8)
    pts = np.rint((((uv - [x0, y0]) + 0.5) * s - 0.5) * 256).astype(np.int32)
    for tri in F:
        cv2.fillConvexPoly(hi, pts[tri], 1, cv2.LINE_8, 8)
    inside = hi[s // 2::s, s // 2::s][: y1 - y0, : x1 - x0].astype(bool)
    sub = mask[y0:y1, x0:x1]
    differ = sub != inside
    if not differ.any():
        return 0, 0.0
    d_in = cv2.distanceTransform(hi, cv2.DIST_L2, 5)
    d_out = cv2.distanceTransform(1 - hi, cv2.DIST_L2, 5)
    r, c = np.nonzero(differ)
    hr, hc = r * s + s // 2, c * s + s // 2
    d = np.where(inside[r, c], d_in[hr, hc], d_out[hr, hc]) / s
    return int(differ.sum()), float(d.max())


def conic_centre(C, radius, K):
    """Centre (u, v) of the ellipse a sphere (centre C (3,) in the camera frame, radius) projects
    to: rays d inside the tangent cone satisfy (d·C)² ≥ |d|²(|C|² − r²), so the image conic is
    A = K⁻ᵀ (C Cᵀ − (|C|² − r²) I) K⁻¹ and its centre solves A[:2, :2] x = −A[:2, 2]. The centroid
    of an ellipse's area is its centre."""
    Q = np.outer(C, C) - (C @ C - radius ** 2) * np.eye(3)
    Ki = np.linalg.inv(K)
    A = Ki.T @ Q @ Ki
    return np.linalg.solve(A[:2, :2], -A[:2, 2])


def single(renderer, plan, k, T):
    """Render object k alone at pose T (the others absent)."""
    P = np.full((len(renderer.meshes), 4, 4), np.nan)
    P[k] = T
    return renderer.render(plan, P)


T_DRILL = g.make_transform(g.so3_exp([1.7, 0.3, -0.5]), [-0.03, 0.06, 0.33])


@pytest.mark.parametrize("backend", BACKENDS)
def test_mask_matches_projected_vertices_pinhole(backend):
    V, F = fine_drill()
    with LabelRenderer([(V, F)], [7], ["drill"], backend=backend) as r:
        plan = pinhole_plan()
        lab = single(r, plan, 0, T_DRILL)
    mask = lab.mask == 7
    uv = project(transform(T_DRILL, V), K_PIN, np.zeros(5))
    inside_img = (uv[:, 0] > -0.5) & (uv[:, 0] < SIZE[0] - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < SIZE[1] - 0.5)
    assert inside_img.all()
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ij = np.rint(uv).astype(int)
    assert grown[ij[:, 1], ij[:, 0]].all(), "a projected vertex falls more than 1 px outside the mask"
    n_diff, dmax = silhouette_disagreement(mask, uv, F)
    # a correct render differs from the exact silhouette only where a pixel centre grazes the
    # edge; a half-pixel offset would give differences up to 0.5 px from it
    assert n_diff <= 0.02 * mask.sum() and dmax <= 0.15, (n_diff, dmax)
    assert lab.px_visib[0] == lab.px_all[0] == mask.sum() and lab.visib_fract[0] == 1.0
    ys, xs = np.nonzero(mask)
    assert tuple(lab.bbox_visib[0]) == (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
    z = transform(T_DRILL, V)[:, 2]
    assert z.min() - 1e-4 <= lab.depth[mask].min() and lab.depth[mask].max() <= z.max() + 1e-4
    assert np.all(lab.depth[~mask] == 0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_rectified_camera_uses_R_and_P(backend):
    V, F = fine_drill()
    R = g.so3_exp([0.02, -0.03, 0.01])
    P = np.array([[590.0, 0, 330.2, -590.0 * 0.06], [0, 590.0, 231.7, 0], [0, 0, 1, 0]])
    model = CameraModel(K_PIN, np.array([-0.2, 0.05, 0, 0, 0]), *SIZE, R=R, P=P)
    plan = camera_plan(model, rectified=True)
    with LabelRenderer([(V, F)], [3], ["drill"], backend=backend) as r:
        lab = single(r, plan, 0, T_DRILL)
    T_rect = g.make_transform(R, np.zeros(3)) @ T_DRILL
    assert np.allclose(lab.T_cam_obj[0], T_rect) and np.allclose(lab.K, P[:, :3]) and not lab.dist.any()
    uv = project(transform(T_rect, V), P[:, :3], np.zeros(5))
    n_diff, dmax = silhouette_disagreement(lab.mask == 3, uv, F)
    assert n_diff <= 0.02 * lab.px_visib[0] and dmax <= 0.15, (n_diff, dmax)


@pytest.mark.parametrize("backend", BACKENDS)
def test_distorted_camera_labels_follow_projectpoints(backend):
    dist = np.array([-0.28, 0.09, 0.0012, -0.0008, 0.0])
    K = np.array([[600.0, 0, 332.1], [0, 570.0, 251.4], [0, 0, 1]])
    plan = pinhole_plan(K, dist)
    assert plan.warped and plan.size[0] > SIZE[0] and plan.size[1] > SIZE[1]
    V, F = fine_drill()
    # near the image corner, where the distortion moves points by many pixels
    T = g.make_transform(g.so3_exp([1.2, 1.0, -0.3]), [-0.12, -0.05, 0.3])
    with LabelRenderer([(V, F)], [5], ["drill"], backend=backend) as r:
        lab = single(r, plan, 0, T)
    mask = lab.mask == 5
    uv = project(transform(T, V), K, dist)
    uv0 = project(transform(T, V), K, np.zeros(5))
    assert np.abs(uv - uv0).max() > 15                   # the distortion matters here
    ok = (uv[:, 0] >= 0) & (uv[:, 0] <= SIZE[0] - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= SIZE[1] - 1)
    assert ok.mean() > 0.9
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ij = np.rint(uv[ok]).astype(int)
    assert grown[ij[:, 1], ij[:, 0]].all()
    # nearest-neighbour warp from the pinhole render: edges within ~0.5 px (+ the grazing band)
    n_diff, dmax = silhouette_disagreement(mask, uv, F)
    assert n_diff <= 0.06 * mask.sum() and dmax <= 0.75, (n_diff, dmax)
    assert np.all(lab.depth[~mask] == 0) and np.all(lab.depth[mask] > 0.2)


def pixel_centroid_inside_conic(C, radius, K, size):
    """Centroid of the pixel centres inside the exact projected sphere (the same quantisation as
    a mask, with no tessellation): p = (u, v, 1) is inside when pᵀ A p ≥ 0 (A of conic_centre)."""
    Q = np.outer(C, C) - (C @ C - radius ** 2) * np.eye(3)
    Ki = np.linalg.inv(K)
    A = Ki.T @ Q @ Ki
    u, v = np.meshgrid(np.arange(size[0], dtype=float), np.arange(size[1], dtype=float))
    p = np.stack([u, v, np.ones_like(u)], -1)
    inside = np.einsum("...i,ij,...j->...", p, A, p) >= 0
    return np.array([u[inside].mean(), v[inside].mean()])


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_centroid_is_the_conic_centre(backend):
    import trimesh
    radius = 0.004
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    plan = pinhole_plan()
    # (u, v, z): near the principal point, off-axis and near the corners; 8 to 21 px radius
    targets = [(347.3, 219.6, 0.12), (351.8, 216.1, 0.25), (520.4, 90.7, 0.16), (60.2, 420.9, 0.12),
               (600.6, 440.3, 0.29), (150.5, 300.25, 0.2)]
    err_conic, err_pixels, naive = [], [], []
    # the full mesh (no level of detail): this measures the renderer's own accuracy
    with LabelRenderer([(sphere.vertices, sphere.faces)], [1], ["ball"], backend=backend, lod_tolerance_px=0) as r:
        for u, v, z in targets:
            C = np.array([(u - K_PIN[0, 2]) / K_PIN[0, 0] * z, (v - K_PIN[1, 2]) / K_PIN[1, 1] * z, z])
            lab = single(r, plan, 0, g.make_transform(np.eye(3), C))
            ys, xs = np.nonzero(lab.mask == 1)
            centroid = np.array([xs.mean(), ys.mean()])
            centre = conic_centre(C, radius, K_PIN)
            err_conic.append(np.linalg.norm(centroid - centre))
            err_pixels.append(np.linalg.norm(centroid - pixel_centroid_inside_conic(C, radius, K_PIN, SIZE)))
            naive.append(np.linalg.norm(centre - [u, v]))
    # the ellipse centre, up to the mask's pixel quantisation (σ ≈ (12πr)^-½ ≈ 0.05 px at 10 px)
    assert max(err_conic) <= 0.1, err_conic
    # the same quantisation of the exact conic: only tessellation and grazing pixels remain
    assert max(err_pixels) <= 0.01, err_pixels
    assert max(naive) > 0.3            # off-axis, the projected centre is not the centroid


def test_backends_agree_on_masks_and_depth(drill_phantom):
    """pyrender (OSMesa) and raycast on the toy camera (distorted), drill in front of the phantom."""
    from session_support import DIST, K, SIZE as TSIZE, poses
    plan = camera_plan(CameraModel(K, DIST, *TSIZE))
    T_ph, T_dr = poses(4)
    out = {}
    for be in BACKENDS:
        with LabelRenderer(drill_phantom, [1, 2], ["drill", "phantom"], backend=be) as r:
            out[be] = [r.render(plan, np.stack([T_dr[i], T_ph[i]])) for i in range(4)]
    for a, b in zip(out["pyrender"], out["raycast"]):
        for oid in (1, 2):
            ma, mb = a.mask == oid, b.mask == oid
            assert (ma & mb).sum() / (ma | mb).sum() >= 0.99
        both = (a.mask == b.mask) & (a.mask > 0)
        assert np.median(np.abs(a.depth[both] - b.depth[both])) <= 1e-4
        assert np.abs(a.visib_fract - b.visib_fract).max() <= 0.01
        assert np.allclose(a.keypoints, b.keypoints, equal_nan=True)


OCCLUSION_CASES = {
    # drill lying behind the phantom, pointing left (−x): most of it and its tip hidden
    "tip_hidden": (g.make_transform(g.so3_exp([0.0, -math.pi / 2, 0.0]), [0.05, 0.0, 0.47]), False),
    # pointing right (+x) from behind the phantom: the tip sticks out, in view
    "tip_in_view": (g.make_transform(g.so3_exp([0.0, math.pi / 2, 0.0]), [-0.03, 0.0, 0.47]), True),
}


@pytest.mark.parametrize("case", list(OCCLUSION_CASES))
def test_occluded_visible_fraction_matches_an_independent_count(pair_renderer, case):
    T_dr, tip_visible = OCCLUSION_CASES[case]
    T_ph = g.make_transform(g.so3_exp([0.0, 0.0, 0.1]), [-0.02, 0.0, 0.4])
    plan = pinhole_plan()
    r = pair_renderer
    lab = r.render(plan, np.stack([T_dr, T_ph]))
    d_dr = single(r, plan, 0, T_dr).depth
    d_ph = single(r, plan, 1, T_ph).depth
    front = (d_dr > 0) & ((d_ph == 0) | (d_dr < d_ph))
    expect = front.sum() / (d_dr > 0).sum()
    assert 0.1 < expect < 0.9                              # genuinely partly hidden
    assert lab.visib_fract[0] == pytest.approx(expect, abs=2e-3)
    assert lab.px_all[0] == (d_dr > 0).sum() and abs(lab.px_visib[0] - front.sum()) <= 0.002 * front.sum()
    ys, xs = np.nonzero(d_dr > 0)
    assert tuple(lab.bbox_obj[0]) == (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
    assert lab.bbox_obj[0][2] > lab.bbox_visib[0][2]      # the hidden part widens the full box
    assert lab.visib_fract[1] == 1.0
    assert bool(lab.keypoint_visible[0]) is tip_visible
    tip_cam = transform(T_dr, np.array([[0, 0, 0.115]]))
    assert np.allclose(lab.keypoints[0], project(tip_cam, K_PIN, np.zeros(5))[0])
    assert lab.keypoint_depth[0] == pytest.approx(tip_cam[0, 2])


@pytest.mark.parametrize("backend", BACKENDS)
def test_roi_render_equals_full_frame(drill_phantom, backend):
    from session_support import DIST, K, SIZE as TSIZE, poses
    T_ph, T_dr = poses(5)
    plans = [camera_plan(CameraModel(K, DIST, *TSIZE)), pinhole_plan()]
    T_dr[2] = OCCLUSION_CASES["tip_hidden"][0]
    with LabelRenderer(drill_phantom, [1, 2], ["drill", "phantom"], backend=backend, roi=True) as a, \
         LabelRenderer(drill_phantom, [1, 2], ["drill", "phantom"], backend=backend, roi=False) as b:
        for plan in plans:
            for i in range(5):
                P = np.stack([T_dr[i], T_ph[i]])
                la, lb = a.render(plan, P), b.render(plan, P)
                assert np.array_equal(la.mask, lb.mask)
                assert np.abs(la.depth - lb.depth).max() <= 1e-5
                for f in ("px_visib", "px_all", "bbox_visib", "bbox_obj", "keypoint_visible"):
                    assert np.array_equal(getattr(la, f), getattr(lb, f)), f
    if backend == "pyrender":
        assert a.backend.n_resizes <= 3                  # the buffer only grows, in 64 px steps


def test_pyrender_backend_keeps_one_program_and_one_buffer(drill_phantom):
    """One shader program is compiled per backend (pyrender's own cache, keyed on OSMesa by a
    ctypes pointer that is new on every call, would compile one per render; ours bypasses it),
    and rectangles of changing sizes are drawn into one framebuffer that only grows."""
    from session_support import poses
    T_ph, T_dr = poses(8)
    with LabelRenderer(drill_phantom, [1, 2], ["drill", "phantom"], backend="pyrender") as r:
        for i in range(8):
            r.render(pinhole_plan(), np.stack([T_dr[i], T_ph[i]]))
        assert r.one_pass and r.backend.n_programs == 1 and r.backend.n_resizes <= 2


def test_back_face_culling_leaves_depth_unchanged():
    """Closed meshes are drawn with back faces culled (an inward-wound one flipped first), open
    ones without: each gives the depth of the same mesh drawn with back faces."""
    import open3d as o3d
    from pipelines.render.backends import PyrenderBackend
    sphere = vf(o3d.geometry.TriangleMesh.create_sphere(radius=30.0, resolution=20))
    inward = (sphere[0], sphere[1][:, ::-1])
    open_cup = (sphere[0], sphere[1][: len(sphere[1]) // 2])
    be = PyrenderBackend([sphere, inward, open_cup])
    assert be.cull == [True, True, False]
    cam = (K_PIN[0, 0], K_PIN[1, 1], K_PIN[0, 2], K_PIN[1, 2])
    rect = (0, 0, *SIZE)
    for T in (g.make_transform(g.so3_exp([0.3, -0.2, 0.1]), [0.01, -0.005, 0.2]),
              g.make_transform(g.so3_exp([2.0, 0.5, 0.0]), [-0.02, 0.01, 0.15])):
        depths = []
        for k in range(3):
            culled = be.render(cam, rect, k, T, 0.005, 0.5)
            be.cull[k], keep = False, be.cull[k]
            depths.append((culled, be.render(cam, rect, k, T, 0.005, 0.5)))
            be.cull[k] = keep
        for culled, full in depths:
            assert np.count_nonzero(full) > 500
            np.testing.assert_array_equal(culled, full)
        np.testing.assert_array_equal(depths[0][0], depths[1][0])
    be.close()


def test_absent_object_has_no_labels(pair_renderer):
    T_ph = g.make_transform(np.eye(3), [0, 0, 0.4])
    lab = pair_renderer.render(pinhole_plan(), np.stack([np.full((4, 4), np.nan), T_ph]))
    assert not lab.present[0] and lab.present[1]
    assert not np.any(lab.mask == 1) and lab.px_visib[0] == lab.px_all[0] == 0 and lab.visib_fract[0] == 0
    assert np.all(lab.bbox_visib[0] == -1) and np.all(lab.bbox_obj[0] == -1)
    assert np.isnan(lab.keypoints[0]).all() and np.isnan(lab.T_cam_obj[0]).all() and not lab.keypoint_visible[0]
    assert lab.visib_fract[1] == 1.0 and np.all(lab.mask[lab.mask > 0] == 2)


def test_object_behind_or_beside_the_camera_is_present_but_unseen(pair_renderer):
    T_behind = g.make_transform(np.eye(3), [0, 0, -0.3])
    T_aside = g.make_transform(np.eye(3), [2.0, 0, 0.3])
    lab = pair_renderer.render(pinhole_plan(), np.stack([T_behind, T_aside]))
    assert lab.present.all() and not lab.mask.any() and not lab.depth.any()
    assert np.all(lab.px_all == 0) and np.all(lab.bbox_obj == -1)
    assert np.isnan(lab.keypoints[0]).all() and lab.keypoint_depth[0] < 0


def test_input_errors(drill_phantom):
    with pytest.raises(RenderError, match="unknown render backend 'vulkan'"):
        LabelRenderer(drill_phantom, [1, 2], ["a", "b"], backend="vulkan")
    with pytest.raises(RenderError, match="unique integers"):
        LabelRenderer(drill_phantom, [1, 1], ["a", "b"], backend="raycast")
    with pytest.raises(RenderError, match="triangles"):
        LabelRenderer([(np.zeros((3, 3)), np.zeros((0, 3), int))], [1], ["a"], backend="raycast")
    with LabelRenderer(drill_phantom, [1, 2], ["a", "b"], backend="raycast") as r:
        with pytest.raises(RenderError, match=r"expected poses \(2, 4, 4\)"):
            r.render(pinhole_plan(), np.eye(4)[None])
        bad = np.stack([np.eye(4), np.eye(4)])
        bad[0, :3, :3] *= 1.1
        with pytest.raises(GeometryError, match="T_cam_a"):
            r.render(pinhole_plan(), bad)
