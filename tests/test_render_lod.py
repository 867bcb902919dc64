"""Levels of detail and reuse in the label renderer (pyrender backend): labels drawn with levels
of detail within the default tolerance differ from the full meshes' only on boundary pixels and
in depth by about the level's measured Hausdorff distance; reusing the render of an object whose
pose did not change gives the labels of drawing it again."""

import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.errors import RenderError
from pipelines.io import CameraModel
from pipelines.render import LabelRenderer, session_labels
from pipelines.render.labels import LOD_TOLERANCE_PX, camera_plan, mesh_levels

from session_support import drill_mesh_mm

# the sample session's left camera (microscope: long focal length, mild distortion)
K_SAMPLE = np.array([[1802.4, 0.0, 323.6], [0.0, 1797.9, 236.1], [0.0, 0.0, 1.0]])
DIST_SAMPLE = np.array([-0.052, 0.021, 1.2e-4, -9e-5, 0.0])


def rounded_box(resolution=70):
    """A smooth closed phantom (ellipsoid 60 × 40 × 24 mm, ~4·r² triangles), metres."""
    import open3d as o3d
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    return np.asarray(m.vertices) * [0.03, 0.02, 0.012], np.asarray(m.triangles)


def scene(n):
    """T_cam_drill (n, 4, 4) moving over a fixed phantom T_cam_phantom, about 0.5 m away."""
    T_ph = g.make_transform(g.so3_exp([0.5, 0.1, 0.2]), [0.0, 0.0, 0.5])
    T_dr = [g.make_transform(g.so3_exp([2.6, 0.3 + 0.05 * i, 0.0]), [0.004 * i - 0.01, 0.002, 0.43]) for i in range(n)]
    return np.array(T_dr), T_ph


@pytest.fixture(scope="module")
def meshes():
    V, F = np.asarray(drill_mesh_mm().vertices) * 1e-3, np.asarray(drill_mesh_mm().triangles)
    return [(V, F), rounded_box()]


def boundary(mask):
    """Pixels with a 4-neighbour of another label."""
    b = np.zeros(mask.shape, bool)
    b[:-1] |= mask[:-1] != mask[1:]
    b[1:] |= mask[1:] != mask[:-1]
    b[:, :-1] |= mask[:, :-1] != mask[:, 1:]
    b[:, 1:] |= mask[:, 1:] != mask[:, :-1]
    return b


def test_levels_are_closed_coarser_and_measured(meshes):
    V, F = meshes[1]
    levels = mesh_levels(V, F)
    assert mesh_levels(V, F) is levels                       # cached per mesh
    faces = [len(Fl) for _, Fl, _ in levels]
    assert len(levels) >= 3 and faces == sorted(faces, reverse=True) and faces[0] <= len(F) // 2 + 1
    h = [hl for _, _, hl in levels]
    assert 0 < h[0] < h[-1] < 0.002                          # metres: well under the 24 mm thickness
    assert mesh_levels(*meshes[0]) == []                     # under LOD_MIN_FACES: the mesh only


@pytest.mark.parametrize("distorted", [False, True])
def test_levels_of_detail_change_only_boundary_pixels(meshes, distorted):
    dist = DIST_SAMPLE if distorted else np.zeros(5)
    plan = camera_plan(CameraModel(K_SAMPLE, dist, 640, 480))
    kw = dict(ids=[1, 2], names=["drill", "phantom"], backend="pyrender", reuse=False)
    T_dr, T_ph = scene(3)
    with LabelRenderer(meshes, lod_tolerance_px=LOD_TOLERANCE_PX, **kw) as lod, \
            LabelRenderer(meshes, lod_tolerance_px=0, **kw) as exact:
        for i in range(3):
            P = np.stack([T_dr[i], T_ph])
            a, b = lod.render(plan, P), exact.render(plan, P)
            assert lod.last_levels[1] >= 1 and exact.last_levels == [0, 0]
            for oid in (1, 2):
                ma, mb = a.mask == oid, b.mask == oid
                assert (ma & mb).sum() / (ma | mb).sum() >= 0.995
            differ = a.mask != b.mask
            near_edge = boundary(b.mask)
            grown = near_edge.copy()                          # within 1 px of an exact boundary
            grown[1:] |= near_edge[:-1]
            grown[:-1] |= near_edge[1:]
            grown[:, 1:] |= near_edge[:, :-1]
            grown[:, :-1] |= near_edge[:, 1:]
            assert differ.any() and not (differ & ~grown).any()
            # depth: the point seen on the phantom (drawn with level l) lies within the level's
            # Hausdorff distance of the full mesh (along the ray it may differ more, at grazing angles)
            h = lod.lod_error[1][lod.last_levels[1]]
            both = (a.mask == 2) & (b.mask == 2)
            assert np.abs(a.depth[both] - b.depth[both]).max() <= 20 * h
            assert distance_to_mesh(plan, a.depth, both, T_ph, meshes[1]).max() <= h + 1e-6


def distance_to_mesh(plan, depth, sel, T, mesh):
    """Distance (m) from the points seen at pixels ``sel`` (camera-frame z ``depth``) to ``mesh``
    at pose T (the pinhole pixel each labelled pixel reads, its ray through plan.cam)."""
    import open3d as o3d
    v, u = np.nonzero(sel)
    if plan.warped:
        u, v = plan.map_xy[v, u, 0].astype(float), plan.map_xy[v, u, 1].astype(float)
    fx, fy, cx, cy = plan.cam
    z = depth[sel].astype(float)
    p = np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z])
    q = (p - T[:3, 3]) @ T[:3, :3]                            # into the mesh frame
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh[0], np.float32)), o3d.core.Tensor(np.asarray(mesh[1], np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(q.astype(np.float32))).numpy()


def test_reusing_an_unchanged_object_gives_the_same_labels(meshes):
    plan = camera_plan(CameraModel(K_SAMPLE, DIST_SAMPLE, 640, 480))
    kw = dict(ids=[1, 2], names=["drill", "phantom"], backend="pyrender")
    T_dr, T_ph = scene(5)
    with LabelRenderer(meshes, **kw) as again, LabelRenderer(meshes, reuse=False, **kw) as fresh:
        drawn = []
        render = again.backend.render

        def counted(cam, rect, k, *a, **k2):
            drawn.append(k)
            return render(cam, rect, k, *a, **k2)
        again.backend.render = counted
        for i in range(5):
            P = np.stack([T_dr[i], T_ph])
            a, b = again.render(plan, P), fresh.render(plan, P)
            differ = a.mask != b.mask
            assert np.count_nonzero(differ & (np.abs(a.depth - b.depth) > 1e-6)) == 0 and differ.sum() <= 2
            assert np.abs(a.depth - b.depth).max() <= 1e-6
            for f in ("px_visib", "px_all", "bbox_visib", "bbox_obj", "keypoint_visible"):
                assert np.array_equal(getattr(a, f), getattr(b, f)), f
    # frame 0 in one pass; from frame 1 object by object, the phantom drawn once (frame 1)
    assert drawn.count(1) == 1 and drawn.count(0) == 4


def test_tolerance_is_recorded_and_checked():
    assert session_labels("pyrender").labels_source == f"pyrender lod {LOD_TOLERANCE_PX:g}px"
    assert session_labels("pyrender", lod_tolerance_px=0).labels_source == "pyrender"
    assert session_labels("raycast").labels_source == "raycast"
    with pytest.raises(RenderError, match="lod_tolerance_px: expected a finite number ≥ 0"):
        session_labels("pyrender", lod_tolerance_px=-1)
    with pytest.raises(RenderError, match="lod_tolerance_px"):
        LabelRenderer([rounded_box(8)], [1], ["a"], backend="raycast", lod_tolerance_px=float("nan"))


def test_cli_default_tolerance_is_the_renderers():
    """`ambfpp render/package --lod-tolerance` default is LOD_TOLERANCE_PX; 0 and a negative value."""
    from pipelines.cli import build_parser
    from pipelines.render.labels import LOD_TOLERANCE_PX
    p = build_parser()
    assert p.parse_args(["render", "s", "--out", "o"]).lod_tolerance == LOD_TOLERANCE_PX
    assert p.parse_args(["package", "s", "-o", "o.h5"]).lod_tolerance == LOD_TOLERANCE_PX
    assert p.parse_args(["package", "s", "-o", "o.h5", "--lod-tolerance", "0"]).lod_tolerance == 0.0
    with pytest.raises(SystemExit):
        p.parse_args(["package", "s", "-o", "o.h5", "--lod-tolerance", "-1"])


def test_levels_are_stored_between_processes_and_a_bad_file_is_replaced(meshes, tmp_path, monkeypatch):
    """The measured levels are written under $AMBFPP_CACHE/lod and read back equal; a damaged
    file is measured again and replaced."""
    from pipelines.render import labels as L
    monkeypatch.setenv("AMBFPP_CACHE", str(tmp_path))
    V, F = meshes[1]
    key = ("levels", "x", 5, 1000, 3000)
    first = L._stored_mesh_levels(key, V, F, 5, 1000, 3000)
    files = list((tmp_path / "lod").glob("x-*.npz"))
    assert len(files) == 1 and first
    again = L._stored_mesh_levels(key, V, F, 5, 1000, 3000)
    for (Va, Fa, ha), (Vb, Fb, hb) in zip(first, again, strict=True):
        np.testing.assert_array_equal(Va, Vb)
        np.testing.assert_array_equal(Fa, Fb)
        assert ha == hb
    files[0].write_bytes(b"not an npz")
    third = L._stored_mesh_levels(key, V, F, 5, 1000, 3000)
    assert len(third) == len(first) and np.load(files[0])["n"] == len(first)
