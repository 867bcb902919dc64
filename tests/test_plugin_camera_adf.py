"""ambf_plugin.camera_adf: the AMBF camera block of a calibrated camera — field of view,
resolution, AMBF's camera axes (checked against AMBF's own setView construction) and the
warnings for what a centred square-pixel pinhole cannot express."""

import math

import numpy as np
import pytest
import yaml

from ambf_plugin.camera_adf import R_CV_AMBF, ambf_camera_pose, camera_adf, camera_adf_files, opencv_camera_pose
from pipelines.errors import PluginError
from pipelines.geometry import invert_transform, transform_points
from pipelines.io import CameraModel, TransformRecord, write_camera_yaml, write_transform_yaml
from conftest import random_transform

W, H = 1280, 1024


def ideal_model(fx=2400.0, fy=2400.0, cx=None, cy=None, skew=0.0, dist=None):
    """A camera AMBF can reproduce exactly unless a keyword says otherwise."""
    cx = (W - 1) / 2 if cx is None else cx
    cy = (H - 1) / 2 if cy is None else cy
    K = np.array([[fx, skew, cx], [0, fy, cy], [0, 0, 1.0]])
    return CameraModel(K=K, dist=np.zeros(5) if dist is None else np.asarray(dist, float), width=W, height=H,
                       name="microscope_left")


def ambf_set_view(location, look_at, up):
    """AMBF's afCamera::setView (chai3d cCamera::set): the camera rotation from the ADF vectors."""
    x = np.subtract(location, look_at)
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def vec(d):
    return np.array([d["x"], d["y"], d["z"]])


def test_fov_resolution_and_clipping_in_the_written_yaml(tmp_path):
    write_camera_yaml(tmp_path / "cam.yaml", ideal_model(fx=2400.0, fy=2400.0))
    msg = camera_adf_files(tmp_path / "cam.yaml", tmp_path / "adf.yaml", name="microscope_left", near=0.05, far=2.0,
                           parent="BODY microscope")
    assert msg.startswith(f"wrote {tmp_path / 'adf.yaml'}") and "warning" not in msg
    doc = yaml.safe_load((tmp_path / "adf.yaml").read_text())
    assert doc["cameras"] == ["microscope_left"] and doc["bodies"] == [] and doc["namespace"] == "/ambf/env/"
    cam = doc["microscope_left"]
    fov = cam["field view angle"]
    assert fov == pytest.approx(2 * math.atan(H / (2 * 2400.0)), abs=1e-15)
    # the pinhole AMBF builds from it (vertical FOV, image height) has our focal length
    assert H / (2 * math.tan(fov / 2)) == pytest.approx(2400.0, rel=1e-12)
    assert cam["publish image resolution"] == {"width": W, "height": H}
    assert cam["publish depth resolution"] == {"width": W, "height": H}
    assert cam["clipping plane"] == {"near": 0.05, "far": 2.0}
    assert cam["parent"] == "BODY microscope" and cam["name"] == "microscope_left"
    assert cam["namespace"] == "cameras/" and cam["publish image"] is True and cam["publish depth"] is False
    # printed without -o: the same document
    printed = camera_adf_files(tmp_path / "cam.yaml", name="microscope_left", near=0.05, far=2.0,
                               parent="BODY microscope")
    assert yaml.safe_load(printed) == doc


def test_axes_match_ambf_set_view(rng):
    T = random_transform(rng)
    adf = camera_adf(ideal_model(), T_parent_camera=T, look_at_distance=0.3)
    b = adf.block
    R = ambf_set_view(vec(b["location"]), vec(b["look at"]), vec(b["up"]))
    np.testing.assert_allclose(R, T[:3, :3] @ R_CV_AMBF, atol=1e-12)
    np.testing.assert_allclose(adf.T_parent_camera[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(vec(b["location"]), T[:3, 3], atol=1e-15)
    # the look-at point lies on AMBF's −x axis; a point up and right in the OpenCV image is +y, +z for AMBF
    T_ambf_parent = invert_transform(adf.T_parent_camera)
    np.testing.assert_allclose(transform_points(T_ambf_parent, vec(b["look at"])), [-0.3, 0, 0], atol=1e-12)
    p_cv = np.array([0.01, -0.02, 0.5])      # right (x > 0), up (y < 0), in front
    p_ambf = transform_points(T_ambf_parent, transform_points(T, p_cv))
    assert p_ambf[0] < 0 and p_ambf[1] > 0 and p_ambf[2] > 0
    np.testing.assert_allclose(opencv_camera_pose(ambf_camera_pose(T)), T, atol=1e-15)
    assert np.linalg.det(R_CV_AMBF) == pytest.approx(1.0)


def _kinds(warnings):
    return sorted(k for w in warnings for k in ("principal point", "fx/fy", "skew", "lens distortion") if w.startswith(k))


@pytest.mark.parametrize("kwargs, kinds", [
    (dict(), []),
    (dict(cx=(W - 1) / 2 + 0.9, cy=(H - 1) / 2 - 0.9), []),             # within a pixel of the centre
    (dict(cx=(W - 1) / 2 + 1.5), ["principal point"]),
    (dict(cy=(H - 1) / 2 - 12.25), ["principal point"]),
    (dict(fx=2400.0 * (1 + 0.5 / (W / 2))), []),                         # 0.5 px at the edge
    (dict(fx=2400.0 * (1 + 2.0 / (W / 2))), ["fx/fy"]),                  # 2 px at the edge
    (dict(skew=0.5), ["skew"]),
    (dict(dist=[0, 0, 1e-5, 0, 0]), ["lens distortion"]),
    (dict(cx=700.0, fx=2500.0, skew=1.0, dist=[-0.1, 0, 0, 0, 0]), ["fx/fy", "lens distortion", "principal point", "skew"]),
])
def test_warnings_exactly_when_ambf_cannot_express_the_camera(kwargs, kinds):
    adf = camera_adf(ideal_model(**kwargs))
    assert _kinds(adf.warnings) == sorted(kinds)
    assert len(adf.warnings) == len(kinds)
    assert all(f"# WARNING: {w}" in adf.text for w in adf.warnings)
    yaml.safe_load(adf.text)


def test_warning_figures():
    pp = camera_adf(ideal_model(cx=(W - 1) / 2 + 3.25, cy=(H - 1) / 2 - 1.5)).warnings[0]
    assert "(+3.25, -1.50) px from the image centre" in pp
    aspect = camera_adf(ideal_model(fx=2424.0)).warnings[0]
    assert "fx/fy = 1.01000" in aspect and f"{0.01 * W / 2:.1f} px" in aspect


def test_distortion_displacement_matches_theory():
    # pure k1: the image corner (normalised radius r_d) is the image of the ideal point at r_u with
    # r_d = r_u (1 + k1 r_u^2); it moved by (r_d - r_u) f
    f, k1 = 2400.0, 0.05
    adf = camera_adf(ideal_model(fx=f, fy=f, dist=[k1, 0, 0, 0, 0]))
    r_d = math.hypot((W - 1) / 2, (H - 1) / 2) / f
    r_u = min(r.real for r in np.roots([k1, 0, 1, -r_d]) if abs(r.imag) < 1e-12 and r.real > 0)
    assert adf.distortion_px == pytest.approx((r_d - r_u) * f, abs=1e-3)
    assert f"up to {adf.distortion_px:.1f} px" in adf.warnings[0]


def test_rectified_camera_uses_p_and_r(rng):
    model = ideal_model(fx=2400.0, fy=2401.0, dist=[-0.2, 0.1, 0, 0, 0])
    R = random_transform(rng)[:3, :3]
    model.R = R
    model.P = np.array([[2300.0, 0, (W - 1) / 2, -2300.0 * 0.02], [0, 2300.0, (H - 1) / 2, 0], [0, 0, 1, 0]])
    adf = camera_adf(model, rectified=True)
    assert adf.warnings == []
    assert adf.fov_rad == pytest.approx(2 * math.atan(H / (2 * 2300.0)))
    # the rectified camera's axes are R applied to the physical camera's: p_rect = R p_cam
    np.testing.assert_allclose(opencv_camera_pose(adf.T_parent_camera)[:3, :3], R.T, atol=1e-12)
    assert len(camera_adf(model).warnings) == 1     # the physical camera: distortion (fx/fy 0.3 px at the edge)


@pytest.mark.parametrize("kwargs, match", [
    (dict(near=0.1, far=0.1), "near < far"),
    (dict(near=0.0), "near < far"),
    (dict(name=" "), "name is empty"),
    (dict(look_at_distance=0.0), "look_at_distance"),
])
def test_rejects_bad_settings(kwargs, match):
    with pytest.raises(PluginError, match=match):
        camera_adf(ideal_model(), **kwargs)


def test_cli_with_pose_file(tmp_path, rng, capsys):
    from pipelines.cli import main
    T = random_transform(rng, scale=0.2)
    write_camera_yaml(tmp_path / "cam.yaml", ideal_model(cx=650.0))
    write_transform_yaml(tmp_path / "X.yaml", TransformRecord(T, parent="microscope_marker", child="microscope_left",
                                                             method="test", n_samples=1))
    rc = main(["plugin", "camera-adf", str(tmp_path / "cam.yaml"), "--name", "microscope_left", "--parent",
               "BODY microscope", "--pose", str(tmp_path / "X.yaml"), "--near", "0.02", "--far", "1.5",
               "-o", str(tmp_path / "adf.yaml")])
    assert not rc
    out = capsys.readouterr().out
    assert "wrote" in out and "warning: principal point" in out
    cam = yaml.safe_load((tmp_path / "adf.yaml").read_text())["microscope_left"]
    np.testing.assert_allclose(vec(cam["location"]), T[:3, 3], atol=1e-15)
    R = ambf_set_view(vec(cam["location"]), vec(cam["look at"]), vec(cam["up"]))
    np.testing.assert_allclose(R, T[:3, :3] @ R_CV_AMBF, atol=1e-12)

    write_transform_yaml(tmp_path / "A.yaml", TransformRecord(np.diag([2.0, 1, 1, 1]), transform_type="affine"))
    with pytest.raises(PluginError, match="must be rigid"):
        camera_adf_files(tmp_path / "cam.yaml", pose=tmp_path / "A.yaml")


# --------------------------------------------------------------------------- names, --into, stereo
from pathlib import Path  # noqa: E402

from ambf_plugin.camera_adf import is_stereo_yaml, update_adf_text  # noqa: E402
from pipelines.io import write_stereo_yaml  # noqa: E402

WORLD = Path(__file__).resolve().parents[1] / "launch_config" / "adf" / "world.yaml"


def _named(name, **kw):
    m = ideal_model(**kw)
    m.name = name
    return m


def test_the_name_comes_from_camera_name(tmp_path):
    write_camera_yaml(tmp_path / "right.yaml", _named("microscope_right", fx=2300.0, fy=2300.0))
    doc = yaml.safe_load(camera_adf_files(tmp_path / "right.yaml"))
    assert doc["cameras"] == ["microscope_right"] and doc["microscope_right"]["name"] == "microscope_right"
    assert yaml.safe_load(camera_adf_files(tmp_path / "right.yaml", name="other"))["cameras"] == ["other"]
    with pytest.raises(PluginError, match="camera name is empty.*--name"):
        camera_adf(_named(""))


def _comments(text):
    return [ln.split("#", 1)[1] for ln in text.splitlines() if "#" in ln]


def test_into_updates_the_block_and_keeps_the_rest_of_the_world(tmp_path):
    world = tmp_path / "world.yaml"
    world.write_text(WORLD.read_text())
    before_text = world.read_text()
    before = yaml.safe_load(before_text)
    write_camera_yaml(tmp_path / "right.yaml", _named("microscope_right", fx=1800.0, fy=1800.0))
    msg = camera_adf_files(tmp_path / "right.yaml", into=world)
    assert msg.startswith(f"updated {world}: AMBF camera 'microscope_right'")
    text = world.read_text()
    after = yaml.safe_load(text)
    cam, old = after["microscope_right"], before["microscope_right"]
    assert cam["field view angle"] == pytest.approx(2 * math.atan(H / (2 * 1800.0)), abs=1e-15)
    assert cam["publish image resolution"] == {"width": W, "height": H}
    assert cam["publish depth resolution"] == {"width": W, "height": H}
    # without --pose / --near / --far the block keeps its pose, clipping planes and publish flags
    for k in ("location", "look at", "up", "clipping plane", "publish image", "publish image interval", "monitor"):
        assert cam[k] == old[k], k
    assert {k: v for k, v in after.items() if k != "microscope_right"} == \
        {k: v for k, v in before.items() if k != "microscope_right"}
    assert _comments(text) == _comments(before_text)                 # every comment, in order
    import difflib
    diff = [d for d in difflib.unified_diff(before_text.splitlines(), text.splitlines(), n=0, lineterm="")
            if d[:1] in "+-" and d[:3] not in ("+++", "---")]
    assert sorted(diff) == sorted(["-  field view angle: 0.35", "-  publish image resolution: {width: 640, height: 480}",
                                   f"+  field view angle: {cam['field view angle']!r}",
                                   f"+  publish image resolution: {{width: {W}, height: {H}}}",
                                   f"+  publish depth resolution: {{width: {W}, height: {H}}}"]), diff
    assert sorted(p.name for p in tmp_path.iterdir()) == ["right.yaml", "world.yaml"]   # no temporary left


def test_into_with_pose_moves_the_block_and_the_scene_still_loads(tmp_path, rng):
    from test_scene_adf import scene_problems
    import shutil
    adf = tmp_path / "adf"
    shutil.copytree(WORLD.parent, adf)
    T = random_transform(rng, scale=0.2)
    write_transform_yaml(tmp_path / "X.yaml", TransformRecord(T, parent="world", child="microscope_left",
                                                             method="test", n_samples=1))
    write_camera_yaml(tmp_path / "left.yaml", _named("microscope_left"))
    camera_adf_files(tmp_path / "left.yaml", into=adf / "world.yaml", pose=tmp_path / "X.yaml", near=0.02, far=3.0)
    cam = yaml.safe_load((adf / "world.yaml").read_text())["microscope_left"]
    np.testing.assert_allclose(vec(cam["location"]), T[:3, 3], atol=1e-15)
    R = ambf_set_view(vec(cam["location"]), vec(cam["look at"]), vec(cam["up"]))
    np.testing.assert_allclose(R, T[:3, :3] @ R_CV_AMBF, atol=1e-12)
    assert cam["clipping plane"] == {"near": 0.02, "far": 3.0}
    assert "# tracked: /atracsys/Microscope/measured_cp" in (adf / "world.yaml").read_text()
    assert scene_problems(adf / "launch.yaml") == []


def test_into_adds_a_missing_camera_to_a_block_list(tmp_path):
    adf = tmp_path / "w.yaml"
    adf.write_text("# my world\nnamespace: /ambf/env/\ncameras:   # the cameras\n  - cam_a\n\ncam_a:\n"
                   "  name: cam_a  # keep me\n  location: {x: 0.0, y: 0.0, z: 1.0}\n"
                   "  look at: {x: 0.0, y: 0.0, z: 0.0}\n  up: {x: 0.0, y: 1.0, z: 0.0}\n")
    write_camera_yaml(tmp_path / "b.yaml", _named("cam_b"))
    camera_adf_files(tmp_path / "b.yaml", into=adf)
    text = adf.read_text()
    doc = yaml.safe_load(text)
    assert doc["cameras"] == ["cam_a", "cam_b"]
    assert doc["cam_b"]["name"] == "cam_b" and doc["cam_b"]["publish image resolution"] == {"width": W, "height": H}
    assert doc["cam_a"] == {"name": "cam_a", "location": {"x": 0.0, "y": 0.0, "z": 1.0},
                            "look at": {"x": 0.0, "y": 0.0, "z": 0.0}, "up": {"x": 0.0, "y": 1.0, "z": 0.0}}
    assert "# keep me" in text and "# the cameras" in text and text.startswith("# my world\n")


def test_into_refuses_what_it_cannot_edit_and_writes_nothing(tmp_path):
    adf = tmp_path / "w.yaml"
    original = "cameras: [cam]\ncam: {name: cam, location: {x: 0, y: 0, z: 1}}\n"
    adf.write_text(original)
    write_camera_yaml(tmp_path / "c.yaml", _named("cam"))
    with pytest.raises(PluginError, match=r"w\.yaml: cam: the block is not an indented mapping"):
        camera_adf_files(tmp_path / "c.yaml", into=adf)
    assert adf.read_text() == original


def _stereo_doc(baseline=0.025):
    import cv2
    K = np.array([[2400.0, 0, (W - 1) / 2], [0, 2400.0, (H - 1) / 2], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    Tv = np.array([-baseline, 0.001, 0.0005])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (W, H), R, Tv.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    T_rl = np.eye(4)
    T_rl[:3, :3], T_rl[:3, 3] = R, Tv
    return {"image_width": W, "image_height": H, "left_camera": "microscope_left", "right_camera": "microscope_right",
            "units": "m", "R": R, "T": Tv, "T_right_left": T_rl, "E": np.eye(3), "F": np.eye(3), "baseline_m":
            float(np.linalg.norm(Tv)), "R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q, "rms_px": 0.1, "n_pairs": 10}


def test_stereo_yaml_gives_both_rectified_cameras_a_baseline_apart(tmp_path):
    doc = _stereo_doc()
    write_stereo_yaml(tmp_path / "stereo.yaml", doc)
    assert is_stereo_yaml(tmp_path / "stereo.yaml")
    adf = yaml.safe_load(camera_adf_files(tmp_path / "stereo.yaml"))
    assert adf["cameras"] == ["microscope_left", "microscope_right"]
    left, right = adf["microscope_left"], adf["microscope_right"]
    assert np.linalg.norm(vec(right["location"]) - vec(left["location"])) == pytest.approx(doc["baseline_m"], abs=1e-12)
    # rectified: both look the same way, the baseline along the image x axis, focal length from P1
    R_l = ambf_set_view(vec(left["location"]), vec(left["look at"]), vec(left["up"]))
    R_r = ambf_set_view(vec(right["location"]), vec(right["look at"]), vec(right["up"]))
    np.testing.assert_allclose(R_l, R_r, atol=1e-9)
    np.testing.assert_allclose(R_l, doc["R1"].T @ R_CV_AMBF, atol=1e-12)
    x_img = R_l @ np.linalg.inv(R_CV_AMBF) @ [1.0, 0, 0]                # the rectified image's x in the parent
    d = vec(right["location"]) - vec(left["location"])
    assert abs(d @ x_img) == pytest.approx(doc["baseline_m"], abs=1e-9)
    assert left["field view angle"] == pytest.approx(2 * math.atan(H / (2 * doc["P1"][1, 1])), abs=1e-15)
    # into the world: both blocks updated, everything else kept
    world = tmp_path / "world.yaml"
    world.write_text(WORLD.read_text())
    before = yaml.safe_load(world.read_text())
    msg = camera_adf_files(tmp_path / "stereo.yaml", into=world)
    assert "'microscope_left' and 'microscope_right'" in msg and f"baseline {doc['baseline_m']:.6g} m" in msg
    after = yaml.safe_load(world.read_text())
    for name in ("microscope_left", "microscope_right"):
        assert after[name]["field view angle"] == pytest.approx(adf[name]["field view angle"], abs=1e-15)
        assert after[name]["location"] == before[name]["location"]
    assert after["main_camera"] == before["main_camera"] and after["light_top"] == before["light_top"]
    with pytest.raises(PluginError, match="different names"):
        camera_adf_files(tmp_path / "stereo.yaml", names=["a", "a"])


def test_cli_into_and_names(tmp_path, capsys):
    from pipelines.cli import main
    write_stereo_yaml(tmp_path / "stereo.yaml", _stereo_doc())
    world = tmp_path / "world.yaml"
    world.write_text(WORLD.read_text())
    assert not main(["plugin", "camera-adf", str(tmp_path / "stereo.yaml"), "--names", "stereo_l", "stereo_r",
                     "--into", str(world)])
    assert "updated" in capsys.readouterr().out
    doc = yaml.safe_load(world.read_text())
    assert doc["cameras"][-2:] == ["stereo_l", "stereo_r"] and doc["stereo_r"]["name"] == "stereo_r"
    assert update_adf_text(world.read_text(), [], where="w") == world.read_text()
