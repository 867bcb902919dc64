"""The one-pass renderer (pyrender backend, passes='auto': all objects of a group of overlapping
rectangles drawn in one pass, silhouettes from the stencil, objects redrawn only where an
overlap needs it) against the per-object path (each object rendered alone and composited on
the CPU), on scenes where objects hide each other: the labels must be the same."""

import math

import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.io import CameraModel
from pipelines.render import LabelRenderer
from pipelines.render.labels import camera_plan

from session_support import DIST, K, SIZE, drill_mesh_mm, phantom_mesh_mm, poses

K_PIN = np.array([[610.0, 0.0, 347.3], [0.0, 575.0, 219.6], [0.0, 0.0, 1.0]])
FIELDS = ("px_visib", "px_all", "bbox_visib", "bbox_obj", "keypoint_visible", "present")


def vf(mesh, scale=1e-3):
    return np.asarray(mesh.vertices) * scale, np.asarray(mesh.triangles)


def z_range(mesh, T):
    z = mesh[0] @ T[2, :3] + T[2, 3]
    return z.min(), z.max()


def assert_same_labels(a, b):
    """ids equal (but for pixels where two surfaces lie at the same depth within float
    rounding), depth to float tolerance, and every statistic equal."""
    differ = a.mask != b.mask
    tie = np.abs(a.depth - b.depth) <= 1e-6
    assert np.count_nonzero(differ & ~tie) == 0
    assert np.count_nonzero(differ) <= 2
    assert np.abs(a.depth - b.depth).max() <= 1e-6
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert np.allclose(a.visib_fract, b.visib_fract, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def pair():
    meshes = [vf(drill_mesh_mm()), vf(phantom_mesh_mm())]
    kw = dict(ids=[3, 9], names=["drill", "phantom"], keypoints=[{"tip": [0, 0, 0.115]}, {}], backend="pyrender")
    with LabelRenderer(meshes, **kw) as one, LabelRenderer(meshes, passes="per-object", **kw) as per:
        yield meshes, one, per


# the drill behind the phantom, pointing left; a drill whose back end is nearer than the
# phantom's top while its tip passes behind it (drawn after the phantom, so its hidden pixels
# need the redraw); and the toy session's sweep in front of the phantom
T_PH = g.make_transform(g.so3_exp([0.0, 0.0, 0.1]), [-0.02, 0.0, 0.4])
SCENES = {
    "behind": (g.make_transform(g.so3_exp([0.0, -math.pi / 2, 0.0]), [0.05, 0.0, 0.47]), T_PH),
    "through": (g.make_transform(g.so3_exp([0.0, -2.2, 0.0]), [0.04, 0.0, 0.43]), T_PH),
}


@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("distorted", [False, True])
def test_one_pass_equals_per_object_where_objects_overlap(pair, scene, distorted):
    meshes, one, per = pair
    plan = camera_plan(CameraModel(K, DIST, *SIZE)) if distorted else \
        camera_plan(CameraModel(K_PIN, np.zeros(5), 640, 480))
    T_dr, T_ph = SCENES[scene]
    P = np.stack([T_dr, T_ph])
    a, b = one.render(plan, P), per.render(plan, P)
    assert one.one_pass and not per.one_pass
    assert 0.05 < a.visib_fract[0] < 0.95                 # the drill is genuinely partly hidden
    if scene == "through":                                 # and it hides part of the phantom
        assert a.visib_fract[1] < 0.97
    if scene == "through":                                 # drawn after the phantom (nearer end)
        assert z_range(meshes[0], T_dr)[0] < z_range(meshes[1], T_ph)[0]
    assert_same_labels(a, b)


def test_one_pass_equals_per_object_over_a_sweep(pair):
    _, one, per = pair
    T_ph, T_dr = poses(6)
    for plan in (camera_plan(CameraModel(K, DIST, *SIZE)), camera_plan(CameraModel(K_PIN, np.zeros(5), 640, 480))):
        for i in range(6):
            P = np.stack([T_dr[i], T_ph[i]])
            assert_same_labels(one.render(plan, P), per.render(plan, P))


def test_more_objects_than_stencil_bits():
    """Ten balls in a diagonal row, each partly behind the next: objects past the stencil's 8
    bits get their silhouettes from a render alone, with the same labels; apart groups are
    drawn as separate rectangles."""
    import trimesh
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.01)
    meshes = [(ball.vertices, ball.faces)] * 11
    P = np.stack([g.make_transform(np.eye(3), [-0.08 + 0.015 * i, -0.05 + 0.01 * i, 0.3 + 0.004 * (i % 3)])
                  for i in range(10)] + [g.make_transform(np.eye(3), [0.12, 0.1, 0.3])])
    plan = camera_plan(CameraModel(K_PIN, np.zeros(5), 640, 480))
    kw = dict(ids=list(range(1, 12)), names=[f"b{i}" for i in range(11)], backend="pyrender")
    with LabelRenderer(meshes, **kw) as one, LabelRenderer(meshes, passes="per-object", **kw) as per:
        a, b = one.render(plan, P), per.render(plan, P)
    hidden = a.visib_fract < 1
    assert hidden[:8].any() and hidden[8:10].any() and a.visib_fract[10] == 1.0
    assert_same_labels(a, b)


def test_passes_must_be_known(pair):
    from pipelines.errors import RenderError
    meshes = pair[0]
    with pytest.raises(RenderError, match="passes: expected one of auto, per-object"):
        LabelRenderer(meshes, [1, 2], ["a", "b"], backend="raycast", passes="two")
