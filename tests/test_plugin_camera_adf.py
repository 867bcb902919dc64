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
