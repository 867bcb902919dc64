"""Scene YAML parsing and the plugin's transform chain, without ROS. Expected poses are computed
with plain numpy / scipy, independently of pipelines.geometry."""

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st
from scipy.linalg import polar
from scipy.spatial.transform import Rotation

from ambf_plugin.chain import (OUTPUT_QUATERNION_TOL, T_OPENCV_AMBFCAM, check_input, check_output, command_pose,
                               make_chain, world_pose)
from ambf_plugin.config import ConfigError, load_scene, read_transform_spec, tf_available
from pipelines.errors import AmbfppError, GeometryError
from pipelines.io import TransformRecord, read_transform_yaml, write_transform_yaml

from conftest import random_transform


def rand_affine(rng):
    A = np.eye(4)
    A[:3, :3] = Rotation.from_quat(rng.normal(size=4)).as_matrix() @ (np.eye(3) + rng.uniform(-0.08, 0.08, (3, 3)))
    A[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    return A


def angle(Ra, Rb):
    return Rotation.from_matrix(Ra.T @ Rb).magnitude()


# --------------------------------------------------------------------------- chain
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 100.0))
def test_world_pose_is_the_scaled_matrix_product(seed, scale):
    rng = np.random.default_rng(seed)
    W, P, T, Q = (random_transform(rng) for _ in range(4))
    out = world_pose(make_chain(W, scale, P, Q), T)
    ref = W @ P @ T @ Q
    np.testing.assert_allclose(out[:3, 3], scale * ref[:3, 3], atol=1e-12 * scale)
    assert angle(out[:3, :3], ref[:3, :3]) < 1e-12
    np.testing.assert_allclose(out[3], [0, 0, 0, 1])


def test_scale_applies_to_translations_only():
    """scale 10: 1 m real = 10 AMBF units; the orientation is not touched."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    T[:3, 3] = [0.1, 0.0, 0.0]
    W = np.eye(4)
    W[:3, 3] = [0.0, 0.2, 0.0]
    out = world_pose(make_chain(W, 10.0), T)
    np.testing.assert_allclose(out[:3, 3], [1.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[:3, :3], T[:3, :3], atol=1e-12)


@given(st.integers(0, 2**31 - 1))
def test_affine_pre_maps_the_origin_affinely_and_the_rotation_by_its_polar_factor(seed):
    rng = np.random.default_rng(seed)
    W, T, Q, A = random_transform(rng), random_transform(rng), random_transform(rng, 0.05), rand_affine(rng)
    out = world_pose(make_chain(W, 2.0, A, Q), T)
    TQ = T @ Q
    p_exp = 2.0 * (W @ A @ np.r_[TQ[:3, 3], 1.0])[:3]
    U, _ = polar(A[:3, :3])                         # A = U H, U the nearest rotation
    np.testing.assert_allclose(out[:3, 3], p_exp, atol=1e-12)
    assert angle(out[:3, :3], W[:3, :3] @ U @ TQ[:3, :3]) < 1e-10
    assert abs(np.linalg.det(out[:3, :3]) - 1) < 1e-12


@given(st.integers(0, 2**31 - 1), st.booleans())
def test_command_pose_fast_path_equals_world_pose(seed, affine):
    rng = np.random.default_rng(seed)
    W, T, Q = random_transform(rng), random_transform(rng), random_transform(rng, 0.1)
    P = rand_affine(rng) if affine else random_transform(rng)
    chain = make_chain(W, 7.5, P, Q)
    ref = world_pose(chain, T)
    p, q = command_pose(chain, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat())
    np.testing.assert_allclose(p, ref[:3, 3], atol=1e-12)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert angle(Rotation.from_quat(q).as_matrix(), ref[:3, :3]) < 1e-10


def test_a_rigid_matrix_given_as_pre_is_the_plain_product():
    rng = np.random.default_rng(4)
    W, P, T = random_transform(rng), random_transform(rng), random_transform(rng)
    assert make_chain(W, 1.0, P).pre_is_rigid
    np.testing.assert_allclose(world_pose(make_chain(W, 1.0, P), T), W @ P @ T, atol=1e-12)


@pytest.mark.parametrize("kw, msg", [
    ({"scale": 0.0}, "scale: must be finite, > 0 and <= 1000"),
    ({"scale": float("nan")}, "scale: must be finite, > 0 and <= 1000"),
    ({"scale": 1e308}, "scale: must be finite, > 0 and <= 1000"),
    ({"T_post": np.array([[1.0, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
     "T_post: translation beyond 10000 m"),
    ({"T_world_tracker": np.array([[1.0, 0, 0, 0], [0, 1, 0, -2e4], [0, 0, 1, 0], [0, 0, 0, 1]])},
     "T_world_tracker: translation beyond 10000 m"),
    ({"T_pre": np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1e5], [0, 0, 0, 1]])}, "T_pre: translation beyond"),
    ({"T_pre": np.diag([1e4, 1.0, 1.0, 1.0])}, "T_pre: the affine map stretches lengths by 1e\\+04"),
    ({"T_pre": np.diag([1.0, 1.0, -1.0, 1.0])}, "reflection"),
    ({"T_pre": np.diag([1.0, 1.0, 0.0, 1.0])}, "singular"),
    ({"T_pre": np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]])}, "last row"),
    ({"T_post": np.diag([1.0, 2.0, 1.0, 1.0])}, "T_post rotation: not orthonormal"),
    ({"T_world_tracker": np.full((4, 4), np.nan)}, "T_world_tracker: contains NaN"),
])
def test_make_chain_rejects_bad_links(kw, msg):
    with pytest.raises(GeometryError, match=msg):
        make_chain(**kw)


def test_ambf_camera_frame_conversion():
    """AMBF (chai3d) cameras look along −x with +z up and +y right; OpenCV looks along +z with
    −y up and +x right. T_OPENCV_AMBFCAM maps one onto the other."""
    R = T_OPENCV_AMBFCAM[:3, :3]
    np.testing.assert_array_equal(R @ [-1, 0, 0], [0, 0, 1])     # AMBF look direction = OpenCV forward
    np.testing.assert_array_equal(R @ [0, 0, 1], [0, -1, 0])     # AMBF up = OpenCV up (−y)
    np.testing.assert_array_equal(R @ [0, 1, 0], [1, 0, 0])      # AMBF right = OpenCV right
    assert np.linalg.det(R) == 1 and np.all(T_OPENCV_AMBFCAM[:3, 3] == 0)


# --------------------------------------------------------------------------- input checks
T0 = 1_700_000_000_000_000_000           # a stamp in ns


@pytest.mark.parametrize("p, q, stamp, last, reason", [
    ([0, 0, 0], [0, 0, 0, 1], 0, None, "hidden"),
    ([np.nan, 0, 0], [0, 0, 0, 1], 0, None, "hidden"),                 # hidden wins over NaN
    ([np.nan, 0, 0], [0, 0, 0, 1], T0, None, "nan"),
    ([0, 0, 0], [0, 0, np.inf, 1], T0, None, "nan"),
    ([0, 0, 0], [0, 0, 0, 1.5], T0, None, "non_unit"),
    ([0, 0, 0], [0, 0, 0, 0], T0, None, "non_unit"),
    ([0, 0, 0], [0, 0, 0, 1], T0, T0, "out_of_order"),                 # equal is not newer
    ([0, 0, 0], [0, 0, 0, 1], T0 - 1, T0, "out_of_order"),             # 1 ns older
    ([0, 0, 0], [0, 0, 0, 1], T0 + 1, T0, None),                       # 1 ns newer
    ([0, 0, 0], [0, 0, 0, 1], None, T0, None),                         # unstamped Pose: no order
    ([np.nan, 0, 0], [0, 0, 0, 1], None, None, "nan"),
])
def test_check_input_reasons(p, q, stamp, last, reason):
    v = check_input(p, q, stamp, last)
    assert v.reason == reason and v.accepted == (reason is None)
    assert (v.T is None) == (reason is not None)
    if reason:
        assert v.detail


def test_check_input_normalises_within_tolerance_and_honours_the_tolerance():
    q = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_quat()
    v = check_input([0.1, 0.2, 0.3], q * (1 + 5e-4), T0)
    assert v.accepted
    np.testing.assert_allclose(v.T[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(v.T[:3, 3], [0.1, 0.2, 0.3])
    assert check_input([0, 0, 0], q * 1.005, T0).reason == "non_unit"
    assert check_input([0, 0, 0], q * 1.005, T0, tol=0.01).accepted


def test_check_input_future_stamps():
    """A stamp more than the margin ahead of the node's clock is `future`; within it, accepted."""
    margin = 1_000_000_000
    v = check_input([0, 0, 0], [0, 0, 0, 1], T0 + margin + 1, None, now=T0, future_margin=margin)
    assert v.reason == "future" and "ahead of the node's clock" in v.detail
    assert check_input([0, 0, 0], [0, 0, 0, 1], T0 + margin, None, now=T0, future_margin=margin).accepted
    # future is decided before out-of-order: a wild stamp is never taken as the last one either way
    assert check_input([0, 0, 0], [0, 0, 0, 1], T0 + 10**15, T0 + 5, now=T0, future_margin=margin).reason == "future"
    # hidden (stamp 0) and NaN still come first; without a clock there is no future check
    assert check_input([0, 0, 0], [0, 0, 0, 1], 0, None, now=T0, future_margin=margin).reason == "hidden"
    assert check_input([0, 0, 0], [0, 0, 0, 1], T0 + 10**15, None).accepted


def test_check_output_refuses_overflow_range_and_non_unit():
    chain = make_chain(scale=2.0)
    p, q = command_pose(chain, (1e308, 1e308, 1e308), (0.0, 0.0, 0.0, 1.0))   # finite input, scale 2 → inf
    assert not np.all(np.isfinite(p))
    assert "NaN/inf" in check_output(p, q, chain.output_limit)
    assert chain.output_limit == 2.0 * 1e4
    assert "beyond 20000" in check_output((0.0, 2.5e4, 0.0), (0, 0, 0, 1.0), chain.output_limit)
    assert check_output((0.0, 1.9e4, 0.0), (0, 0, 0, 1.0), chain.output_limit) is None
    assert "not unit" in check_output((0, 0, 0), (0, 0, 0, 1 + 10 * OUTPUT_QUATERNION_TOL), 1.0)
    assert "not unit" in check_output((0, 0, 0), (0, 0, 0, 0), 1.0)
    assert "NaN/inf" in check_output((0, 0, 0), (0, 0, float("nan"), 1), 1.0)


# --------------------------------------------------------------------------- scene files
@pytest.fixture
def files(tmp_path):
    """Transform files written as the toolkit writes its results, plus the truth."""
    rng = np.random.default_rng(99)
    truth = {"W": random_transform(rng), "tip": np.eye(4), "X": random_transform(rng, 0.1), "A": rand_affine(rng),
             "phantom": random_transform(rng)}
    truth["tip"][:3, 3] = [0.0, 0.0, 0.17]
    cov = np.diag([1e-8] * 3 + [1e-6] * 3)
    write_transform_yaml(tmp_path / "world.yaml", TransformRecord(truth["W"], "world", "tracker", covariance=cov))
    write_transform_yaml(tmp_path / "tip.yaml", TransformRecord(truth["tip"], "drill_marker", "tip", method="pivot"))
    (tmp_path / "calib").mkdir()
    write_transform_yaml(tmp_path / "calib" / "hand_eye.yaml", TransformRecord(truth["X"], "marker", "cam"))
    write_transform_yaml(tmp_path / "haptic.yaml",
                         TransformRecord(truth["A"], "tracker", "haptic", transform_type="affine", method="affine"))
    write_transform_yaml(tmp_path / "phantom_inv.yaml",
                         TransformRecord(np.linalg.inv(truth["phantom"]), "phantom", "tracker"))
    return tmp_path, truth


def full_doc():
    return {
        "world": {"T_world_tracker": "world.yaml", "scale": 10},
        "rate_hz": 60, "status_rate_hz": 2, "log_period_s": 0, "quaternion_tolerance": 0.002,
        "namespace": "/ambf/env/", "tf": True,
        "objects": {
            "drill": {"kind": "body", "topic": "/atracsys/Drill/measured_cp", "T_post": "tip.yaml"},
            "microscope": {"kind": "camera", "topic": "/atracsys/Microscope/measured_cp",
                           "T_post": {"file": "calib/hand_eye.yaml"}},
            "stylus": {"kind": "body", "topic": "/haptic/pose", "type": "TransformStamped",
                       "T_pre": {"file": "haptic.yaml"}},
            "probe": {"kind": "body", "topic": "/atracsys/Drill/measured_cp", "type": "PoseStamped",
                      "T_post": {"translation": [0, 0, 170], "units": "mm"}, "tf_frame": "probe_tip",
                      "command_topic": "/ambf/env/other/probe/Command"},
            "endoscope": {"kind": "camera", "topic": "/endo", "type": "Pose", "optical_frame": "ambf"},
            "phantom": {"kind": "body", "pose": {"file": "phantom_inv.yaml", "inverse": True}},
        }}


def write_scene(folder, doc, name="scene.yaml"):
    p = folder / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def test_full_scene_parses_every_key(files, monkeypatch, tmp_path_factory):
    folder, truth = files
    path = write_scene(folder, full_doc())
    monkeypatch.chdir(tmp_path_factory.mktemp("elsewhere"))           # relative to the scene, not the cwd
    if not tf_available():
        with pytest.raises(ConfigError, match="tf: .*python3-tf2-msgs"):
            load_scene(path)
        return
    s = load_scene(path)
    assert (s.rate_hz, s.status_rate_hz, s.log_period_s, s.quaternion_tolerance) == (60, 2, 0, 0.002)
    assert s.tf_parent == "world" and s.scale == 10 and s.namespace == "/ambf/env/"
    np.testing.assert_allclose(s.T_world_tracker, truth["W"], atol=1e-12)
    o = {x.name: x for x in s.objects}
    assert [x.name for x in s.objects] == ["drill", "microscope", "stylus", "probe", "endoscope", "phantom"]
    assert o["drill"].command_topic == "/ambf/env/drill/Command" and o["drill"].input_type == "PoseStamped"
    assert o["microscope"].command_topic == "/ambf/env/cameras/microscope/Command"
    assert o["probe"].command_topic == "/ambf/env/other/probe/Command" and o["probe"].tf_frame == "probe_tip"
    assert o["drill"].tf_frame == "drill" and o["stylus"].input_type == "TransformStamped"
    assert o["phantom"].fixed and o["phantom"].topic is None and not o["drill"].fixed
    assert s.topics == {"/atracsys/Drill/measured_cp": "PoseStamped", "/atracsys/Microscope/measured_cp": "PoseStamped",
                        "/haptic/pose": "TransformStamped", "/endo": "Pose"}
    assert o["drill"].sources["T_post"].endswith("tip.yaml")

    rng = np.random.default_rng(1)
    T = random_transform(rng)
    W, S = truth["W"], 10.0

    def scaled(M):
        M = M.copy()
        M[:3, 3] *= S
        return M

    np.testing.assert_allclose(world_pose(o["drill"].chain, T), scaled(W @ T @ truth["tip"]), atol=1e-9)
    np.testing.assert_allclose(world_pose(o["probe"].chain, T), scaled(W @ T @ truth["tip"]), atol=1e-9)
    R_cv_ambf = np.column_stack([[0, 0, -1], [1, 0, 0], [0, -1, 0]])
    cam = W @ T @ truth["X"]
    cam[:3, :3] = cam[:3, :3] @ R_cv_ambf
    np.testing.assert_allclose(world_pose(o["microscope"].chain, T), scaled(cam), atol=1e-9)
    np.testing.assert_allclose(world_pose(o["endoscope"].chain, T), scaled(W @ T), atol=1e-9)   # optical_frame ambf
    A = truth["A"]
    p = S * (W @ A @ np.r_[T[:3, 3], 1])[:3]
    out = world_pose(o["stylus"].chain, T)
    np.testing.assert_allclose(out[:3, 3], p, atol=1e-9)
    assert angle(out[:3, :3], W[:3, :3] @ polar(A[:3, :3])[0] @ T[:3, :3]) < 1e-9
    np.testing.assert_allclose(o["phantom"].fixed_pose, scaled(W @ truth["phantom"]), atol=1e-9)


def test_defaults(tmp_path):
    s = load_scene(write_scene(tmp_path, {"objects": {"tool": {"kind": "body", "topic": "/t"}}}))
    assert (s.rate_hz, s.status_rate_hz, s.log_period_s, s.quaternion_tolerance) == (50, 1, 5, 1e-3)
    assert s.tf_parent is None and s.scale == 1 and np.array_equal(s.T_world_tracker, np.eye(4))
    np.testing.assert_array_equal(world_pose(s.objects[0].chain, np.eye(4)), np.eye(4))


def test_custom_namespace_and_tf_parent(tmp_path):
    doc = {"namespace": "/sim/", "objects": {"cam": {"kind": "camera", "topic": "/t"}, "b": {"kind": "body", "topic": "/t"}}}
    s = load_scene(write_scene(tmp_path, doc))
    assert [o.command_topic for o in s.objects] == ["/sim/cameras/cam/Command", "/sim/b/Command"]
    if tf_available():
        doc["tf"] = {"parent_frame": "ambf_world"}
        assert load_scene(write_scene(tmp_path, doc)).tf_parent == "ambf_world"


@pytest.mark.parametrize("spec, kind", [
    ({"matrix": [[0, -1, 0, 10], [1, 0, 0, 20], [0, 0, 1, 30], [0, 0, 0, 1]], "units": "mm"}, "matrix"),
    ({"translation": [0.01, 0.02, 0.03], "quaternion_xyzw": [0, 0, 0.7071067811865476, 0.7071067811865476]}, "pose"),
    ({"translation": [10, 20, 30], "quaternion_xyzw": [0, 0, 0.7071067811865476, 0.7071067811865476], "units": "mm",
      "inverse": True}, "inverse"),
])
def test_inline_transform_forms(tmp_path, spec, kind):
    ref = np.array([[0, -1, 0, 0.01], [1, 0, 0, 0.02], [0, 0, 1, 0.03], [0, 0, 0, 1.0]])
    if kind == "inverse":
        ref = np.linalg.inv(ref)
    t = read_transform_spec(tmp_path / "s.yaml", "objects.x.T_post", spec)
    np.testing.assert_allclose(t.matrix, ref, atol=1e-12)
    assert t.source == "inline" and t.transform_type == "rigid"


def test_transform_files_round_trip_and_inverse(files):
    folder, truth = files
    rec = read_transform_yaml(folder / "world.yaml")                    # written by write_transform_yaml
    assert rec.covariance.shape == (6, 6) and rec.parent == "world"
    t = read_transform_spec(folder / "s.yaml", "world.T_world_tracker", {"file": "world.yaml", "inverse": True})
    np.testing.assert_allclose(t.matrix @ truth["W"], np.eye(4), atol=1e-12)
    a = read_transform_spec(folder / "s.yaml", "objects.s.T_pre", {"file": "haptic.yaml", "inverse": True},
                            allow_affine=True)
    assert a.transform_type == "affine"
    np.testing.assert_allclose(a.matrix @ truth["A"], np.eye(4), atol=1e-12)


# --------------------------------------------------------------------------- errors
def _set(doc, dotted, value):
    keys = dotted.split(".")
    d = doc
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    if value is _DEL:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


_DEL = object()
ORTHO_BAD = [[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]

ERRORS = [
    ("objets", {}, "scene.yaml: objets: unknown key (expected one of objects, world"),
    ("objects.drill.T_psot", "tip.yaml", "scene.yaml: objects.drill.T_psot: unknown key"),
    ("objects.drill.T_post", {"file": "nope/tip2.yaml"}, "scene.yaml: objects.drill.T_post.file: no such file 'nope/tip2.yaml'"),
    ("objects.drill.T_post", "missing.yaml", "scene.yaml: objects.drill.T_post: no such file 'missing.yaml'"),
    ("objects.drill.T_post", {"matrix": ORTHO_BAD}, "objects.drill.T_post.matrix: rotation: not orthonormal"),
    ("objects.drill.T_post", {"matrix": [[1, 0, 0, 0]] * 4}, "objects.drill.T_post.matrix: "),
    ("objects.drill.T_post", {"matrix": [[1, 0, 0]] * 3}, "objects.drill.T_post.matrix: expected shape (4, 4), got (3, 3)"),
    ("objects.drill.T_post", {"matrix": [[float("nan"), 0, 0, 0]] * 4}, "objects.drill.T_post.matrix: contains NaN"),
    ("objects.drill.T_post", {"matrix": [["a", 0, 0, 0]] * 4}, "objects.drill.T_post.matrix: expected 4×4 numbers"),
    ("objects.drill.T_post", {"translation": [0, 0]}, "objects.drill.T_post.translation: expected shape (3,)"),
    ("objects.drill.T_post", {"quaternion_xyzw": [0, 0, 0, 2]}, "objects.drill.T_post.quaternion_xyzw: not a unit quaternion"),
    ("objects.drill.T_post", {"matrix": np.eye(4).tolist(), "units": "inch"}, "objects.drill.T_post.units: expected one of m, mm"),
    ("objects.drill.T_post", {"file": "tip.yaml", "units": "mm"}, "objects.drill.T_post.units: not allowed with 'file'"),
    ("objects.drill.T_post", {"file": "tip.yaml", "inverse": "yes"}, "objects.drill.T_post.inverse: expected true or false"),
    ("objects.drill.T_post", {}, "objects.drill.T_post: give one of"),
    ("objects.drill.T_post", 3, "objects.drill.T_post: expected a mapping, got int 3"),
    ("objects.drill.T_post", {"file": "haptic.yaml"}, "objects.drill.T_post.file: an affine transform is allowed only as T_pre"),
    ("objects.drill.T_post", {"file": "bad_matrix.yaml"}, "objects.drill.T_post.file: "),
    ("world.T_world_tracker", "haptic.yaml", "world.T_world_tracker: an affine transform is allowed only as T_pre; "
                                             "this link must be rigid (give the world's scale with world.scale)"),
    ("world.scale", 0, "scene.yaml: world.scale: must be > 0, got 0"),
    ("world.scale", "big", "world.scale: expected a number, got str 'big'"),
    ("world.origin", [0, 0, 0], "world.origin: unknown key (expected one of T_world_tracker, scale)"),
    ("rate_hz", -5, "rate_hz: must be > 0"),
    ("rate_hz", True, "rate_hz: expected a number, got bool True"),
    ("log_period_s", -1, "log_period_s: must be >= 0"),
    ("quaternion_tolerance", 0, "quaternion_tolerance: must be > 0"),
    ("namespace", "ambf/env", "namespace: expected a namespace that starts and ends with '/'"),
    ("tf", {"parent": "w"}, "tf.parent: unknown key (expected one of parent_frame)"),
    ("objects.drill.kind", "robot", "objects.drill.kind: expected one of body, camera, got str 'robot'"),
    ("objects.drill.kind", _DEL, "objects.drill: missing key 'kind'"),
    ("objects.drill.topic", _DEL, "objects.drill: give exactly one of 'topic'"),
    ("objects.drill.pose", "tip.yaml", "objects.drill: give exactly one of 'topic'"),
    ("objects.drill.topic", "not a topic", "objects.drill.topic: expected a ROS topic name"),
    ("objects.drill.topic", 5, "objects.drill.topic: expected a ROS topic name, got int 5"),
    ("objects.drill.type", "Odometry", "objects.drill.type: expected one of PoseStamped, TransformStamped, Pose"),
    ("objects.drill.optical_frame", "opencv", "objects.drill.optical_frame: only a camera has an optical frame"),
    ("objects.cam.optical_frame", "opengl", "objects.cam.optical_frame: expected one of opencv, ambf"),
    ("objects.fixed.type", "Pose", "objects.fixed.type: a fixed object (pose) has no input type"),
    ("objects.cam.type", "Pose", "objects.cam.type: Pose on /atracsys/Drill/measured_cp, but objects.drill reads it as PoseStamped"),
    ("objects.cam.command_topic", "/ambf/env/drill/Command", "objects.cam.command_topic: /ambf/env/drill/Command is already commanded by objects.drill"),
    ("objects.bad name", {"kind": "body", "topic": "/x"}, "objects.bad name: expected an AMBF object name"),
    ("objects", {}, "scene.yaml: objects: expected a non-empty mapping"),
    ("objects", _DEL, "scene.yaml: missing key 'objects'"),
    # range checks (issue 13): the toolkit's one coordinate limit, a bounded scale and tolerance
    ("objects.drill.T_post", {"translation": [1e308, 0, 0]},
     "scene.yaml: objects.drill.T_post.translation: translation 1e+308 m is beyond 10000 m"),
    ("objects.drill.T_post", {"matrix": [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
     "scene.yaml: objects.drill.T_post.matrix: translation 1e+308 m is beyond 10000 m"),
    ("objects.drill.T_post", {"translation": [0, 0, 2e7], "units": "mm"},
     "objects.drill.T_post.translation: translation 20000 m is beyond 10000 m"),
    ("objects.fixed.pose", {"translation": [0, 2e4, 0]}, "objects.fixed.pose.translation: translation 20000 m"),
    ("world.T_world_tracker", {"translation": [0, 0, -1e300]}, "world.T_world_tracker.translation: translation 1e+300"),
    ("objects.drill.T_pre", {"matrix": [[1e4, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                             "transform_type": "affine"}, "objects.drill: T_pre: the affine map stretches lengths"),
    ("world.scale", 1e308, "scene.yaml: world.scale: must be <= 1000"),
    ("world.scale", 2000, "scene.yaml: world.scale: must be <= 1000"),
    ("quaternion_tolerance", 1, "scene.yaml: quaternion_tolerance: must be <= 0.5"),
    ("quaternion_tolerance", float("inf"), "quaternion_tolerance: expected a finite number"),
    ("future_margin_s", 0, "scene.yaml: future_margin_s: must be > 0"),
    ("future_margin_s", 1e9, "scene.yaml: future_margin_s: must be <= 3600"),
    ("future_margin_s", "1 s", "future_margin_s: expected a number"),
    # camera calibration → camera_info
    ("objects.drill.calibration", "left.yaml", "objects.drill.calibration: only a camera has a calibration"),
    ("objects.drill.camera_info_frame", "x", "objects.drill.camera_info_frame: only a camera has a camera_info frame"),
    ("objects.cam.camera_info_frame", "cam_optical", "objects.cam.camera_info_frame: needs 'calibration'"),
    ("objects.cam.calibration", "nope.yaml", "objects.cam.calibration: no such file 'nope.yaml'"),
    ("objects.cam.calibration", "tip.yaml", "objects.cam.calibration: "),
    ("objects.cam.calibration", 3, "objects.cam.calibration: expected a camera calibration YAML path"),
]


@pytest.mark.parametrize("key, value, message", ERRORS, ids=[e[0] + ":" + str(i) for i, e in enumerate(ERRORS)])
def test_config_errors_name_the_file_and_the_key(files, key, value, message):
    folder, _ = files
    (folder / "bad_matrix.yaml").write_text(yaml.safe_dump({"matrix": ORTHO_BAD}))
    doc = {"objects": {"drill": {"kind": "body", "topic": "/atracsys/Drill/measured_cp", "T_post": "tip.yaml"},
                       "cam": {"kind": "camera", "topic": "/atracsys/Drill/measured_cp"},
                       "fixed": {"kind": "body", "pose": "tip.yaml"}}}
    _set(doc, key, value)
    path = write_scene(folder, doc)
    with pytest.raises(ConfigError) as e:
        load_scene(path)
    text = str(e.value)
    assert message in text, text
    assert text.startswith(str(path) + ":") and "\n" not in text
    assert isinstance(e.value, AmbfppError)


def test_yaml_syntax_and_shape_errors(tmp_path):
    p = tmp_path / "scene.yaml"
    p.write_text("objects:\n  drill: {kind: body\n")
    with pytest.raises(ConfigError, match=r"scene\.yaml:\d+: not valid YAML"):
        load_scene(p)
    p.write_text("- a list\n")
    with pytest.raises(ConfigError, match="scene.yaml: expected a mapping"):
        load_scene(p)
    with pytest.raises(ConfigError, match="nothere.yaml"):
        load_scene(tmp_path / "nothere.yaml")


def test_camera_calibration_keys(tmp_path):
    """`calibration` is read with pipelines.io.read_camera_yaml; camera_info goes beside the command
    (the command topic's folder) with the frame the scene names (default <tf_frame>_optical)."""
    from pipelines.io import CameraModel, write_camera_yaml
    K = np.array([[800.0, 0, 320], [0, 810.0, 240], [0, 0, 1]])
    (tmp_path / "cal").mkdir()
    write_camera_yaml(tmp_path / "cal" / "left.yaml", CameraModel(K=K, dist=[0.1, -0.2, 0, 0], width=640, height=480))
    doc = {"tf": False, "objects": {
        "left": {"kind": "camera", "topic": "/t", "calibration": "cal/left.yaml", "tf_frame": "scope"},
        "other": {"kind": "camera", "topic": "/t", "calibration": str(tmp_path / "cal" / "left.yaml"),
                  "command_topic": "/sim/cams/other/Command", "camera_info_frame": "other_optical_frame"},
        "plain": {"kind": "camera", "topic": "/t"}}}
    o = {x.name: x for x in load_scene(write_scene(tmp_path, doc)).objects}
    np.testing.assert_array_equal(o["left"].camera_model.K, K)
    assert o["left"].camera_model.distortion_model == "plumb_bob" and o["left"].camera_model.dist.size == 4
    assert o["left"].camera_info_topic == "/ambf/env/cameras/left/camera_info"
    assert o["left"].camera_info_frame == "scope_optical"
    assert o["left"].sources["calibration"].endswith("left.yaml")
    assert o["other"].camera_info_topic == "/sim/cams/other/camera_info"
    assert o["other"].camera_info_frame == "other_optical_frame"
    assert o["plain"].camera_model is None and o["plain"].camera_info_topic is None


def test_shipped_scene_loads_with_both_cameras_calibrated():
    from pathlib import Path
    s = load_scene(Path(__file__).resolve().parents[1] / "launch_config" / "config" / "scene.yaml")
    cams = {o.name: o for o in s.objects if o.kind == "camera"}
    assert set(cams) == {"microscope_left", "microscope_right"}
    assert all(c.camera_model is not None for c in cams.values())
    # the right camera of the stereo pair: P[0, 3] = -fx · baseline (24 mm between the hand-eye frames)
    right = cams["microscope_right"].camera_model
    assert right.P[0, 3] == pytest.approx(-right.P[0, 0] * 0.024)
    assert s.future_margin_s == 1.0
