"""sensor_msgs/CameraInfo for every calibrated camera (issue 13), against a real rosmaster.

The node runs as a subprocess with a scene whose camera ``microscope_left`` has a ROS
camera_calibration YAML (written here with pipelines.io.write_camera_yaml: plumb_bob, a stereo
projection matrix with a baseline term). A peer reads the published CameraInfo back; it is checked

* field by field against the YAML, as ``camera_calibration_parsers`` maps the two (image_width /
  image_height → width / height, camera_matrix → K, distortion_model, distortion_coefficients →
  D, rectification_matrix → R, projection_matrix → P, all row-major), by writing the message back
  to a YAML and reading it with the toolkit's reader;
* through ``image_geometry.PinholeCameraModel.fromCameraInfo`` when image_geometry is importable
  (Debian's python3-image-geometry; it is not in this venv), else through :func:`pinhole_from_info`,
  which does what fromCameraInfo (image_geometry 1.16, cameramodels.py) does with a message:
  K, R, P reshaped row-major to 3×3 / 3×3 / 3×4, D to n×1 (None when empty), binning
  ``max(1, binning)``, an all-zero ROI meaning the full image, then K and P divided by the binning
  and shifted by the ROI offset, ``tf_frame = header.frame_id``, ``stamp = header.stamp``. So a
  message with binning 0 and a zero ROI must give back exactly the YAML's K and P, and
  ``project3dToPixel`` = P · [X; 1] dehomogenised.
"""

import time

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from ambf_plugin.config import tf_available
from pipelines.io import CameraModel, TransformRecord, read_camera_yaml, write_camera_yaml, write_transform_yaml
from ros_support import node_with_peer

pytest.importorskip("rospy")

NODE = "plugin_camera_info"
MICRO = "/atracsys/Microscope/measured_cp"
LEFT_CMD, RIGHT_CMD = "/ambf/env/cameras/microscope_left/Command", "/ambf/env/cameras/microscope_right/Command"
LEFT_INFO, RIGHT_INFO = "/ambf/env/cameras/microscope_left/camera_info", "/ambf/env/cameras/microscope_right/camera_info"
FRAME = "microscope_left_optical_frame"
K = np.array([[1402.5, 0.0, 961.25], [0.0, 1398.75, 541.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.087, 0.0012, -0.0007, 0.013])
R_RECT = Rotation.from_rotvec([0.003, -0.01, 0.002]).as_matrix()
P = np.array([[1390.0, 0.0, 955.0, -1390.0 * 0.0052], [0.0, 1390.0, 540.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
X = np.eye(4)
X[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
X[:3, 3] = [0.01, -0.03, 0.12]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    (d / "calib").mkdir()
    write_camera_yaml(d / "calib" / "left.yaml", CameraModel(K=K, dist=DIST, width=1920, height=1080,
                                                              name="microscope_left", R=R_RECT, P=P))
    write_transform_yaml(d / "hand_eye.yaml", TransformRecord(X, parent="marker", child="left_camera"))
    tf = tf_available()
    (d / "scene.yaml").write_text(yaml.safe_dump({
        "rate_hz": 50, "status_rate_hz": 5, "log_period_s": 0, "tf": tf,
        "objects": {"microscope_left": {"kind": "camera", "topic": MICRO, "T_post": "hand_eye.yaml",
                                        "calibration": "calib/left.yaml", "camera_info_frame": FRAME},
                    "microscope_right": {"kind": "camera", "topic": MICRO}}}))
    subs = {LEFT_CMD: "CameraCmd", RIGHT_CMD: "CameraCmd", LEFT_INFO: "CameraInfo", f"/{NODE}/status": "String"}
    if tf:
        subs["/tf"] = "TFMessage"
    with node_with_peer(tmp_path_factory, d / "scene.yaml", NODE, {MICRO: "PoseStamped"}, subs) as (peer, master, _, _):
        yield peer, master, d, tf


def pinhole_from_info(msg):
    """What image_geometry's PinholeCameraModel.fromCameraInfo keeps of a CameraInfo (see the module
    docstring): a dict K, D, R, P, width, height, tf_frame, stamp."""
    mk = (lambda rows, cols, v: np.array(v, dtype=np.float64).reshape(rows, cols))
    Km, Pm = mk(3, 3, msg.K), mk(3, 4, msg.P)
    bx, by = max(1, msg.binning_x), max(1, msg.binning_y)
    roi = msg.roi
    x_off, y_off = (0, 0) if (roi.x_offset, roi.y_offset, roi.width, roi.height) == (0, 0, 0, 0) \
        else (roi.x_offset, roi.y_offset)
    Km[0, 0] /= bx
    Km[1, 1] /= by
    Km[0, 2] = (Km[0, 2] - x_off) / bx
    Km[1, 2] = (Km[1, 2] - y_off) / by
    Pm[0, 0] /= bx
    Pm[1, 1] /= by
    Pm[0, 2] = (Pm[0, 2] - x_off) / bx
    Pm[1, 2] = (Pm[1, 2] - y_off) / by
    return {"K": Km, "D": mk(len(msg.D), 1, msg.D) if msg.D else None, "R": mk(3, 3, msg.R), "P": Pm,
            "width": msg.width, "height": msg.height, "tf_frame": msg.header.frame_id, "stamp": msg.header.stamp,
            "project": lambda p: tuple((Pm @ np.r_[p, 1.0])[:2] / (Pm @ np.r_[p, 1.0])[2])}


def interpret(msg):
    try:
        from image_geometry import PinholeCameraModel
    except ImportError:
        return pinhole_from_info(msg)
    m = PinholeCameraModel()
    m.fromCameraInfo(msg)
    return {"K": np.asarray(m.K), "D": None if m.D is None else np.asarray(m.D), "R": np.asarray(m.R),
            "P": np.asarray(m.P), "width": m.width, "height": m.height, "tf_frame": m.tf_frame, "stamp": m.stamp,
            "project": m.project3dToPixel}


def to_message(fields):
    """The peer's JSON fields back into a sensor_msgs/CameraInfo."""
    import rospy
    from sensor_msgs.msg import CameraInfo, RegionOfInterest
    x, y, h, w, rect = fields["roi"]
    msg = CameraInfo(width=fields["width"], height=fields["height"], distortion_model=fields["distortion_model"],
                     D=fields["D"], K=fields["K"], R=fields["R"], P=fields["P"], binning_x=fields["binning_x"],
                     binning_y=fields["binning_y"],
                     roi=RegionOfInterest(x_offset=x, y_offset=y, height=h, width=w, do_rectify=rect))
    msg.header.frame_id = fields["frame_id"]
    msg.header.stamp = rospy.Time(fields["stamp_ns"] // 10**9, fields["stamp_ns"] % 10**9)
    return msg


def test_camera_info_is_the_calibration_yaml(rig, tmp_path):
    peer, _, d, _ = rig
    start = peer.count(LEFT_INFO)
    peer.publish(MICRO, [[time.time_ns()] + [0.1, 0.2, 0.3, 0, 0, 0, 1]])
    assert peer.wait(LEFT_INFO, start + 3, timeout=3.0) >= start + 3
    fields = peer.rows(LEFT_INFO, start)[-1][2]
    msg = to_message(fields)
    cam = interpret(msg)
    ref = read_camera_yaml(d / "calib" / "left.yaml")
    assert (cam["width"], cam["height"]) == (1920, 1080) and msg.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(cam["K"], K)
    np.testing.assert_array_equal(cam["P"], P)
    np.testing.assert_array_equal(cam["R"], ref.R)          # the reader re-orthonormalises nothing here
    np.testing.assert_array_equal(np.ravel(cam["D"]), DIST)
    assert cam["tf_frame"] == FRAME
    point = np.array([0.02, -0.01, 0.25])
    u, v = cam["project"](point)
    h = P @ np.r_[point, 1.0]
    assert (u, v) == pytest.approx((h[0] / h[2], h[1] / h[2]), abs=1e-9)
    # camera_calibration_parsers' mapping: the message written back as a camera YAML is the file
    back = CameraModel(K=np.reshape(msg.K, (3, 3)), dist=msg.D, width=msg.width, height=msg.height,
                       name=ref.name, distortion_model=msg.distortion_model, R=np.reshape(msg.R, (3, 3)),
                       P=np.reshape(msg.P, (3, 4)))
    write_camera_yaml(tmp_path / "back.yaml", back)
    again = read_camera_yaml(tmp_path / "back.yaml")
    for key in ("K", "dist", "R", "P"):
        np.testing.assert_array_equal(getattr(again, key), getattr(ref, key), err_msg=key)
    assert (fields["binning_x"], fields["binning_y"], fields["roi"]) == (0, 0, [0, 0, 0, 0, False])


def test_camera_info_goes_with_every_command_and_carries_its_stamp(rig):
    peer, _, _, _ = rig
    start_cmd, start_info = peer.count(LEFT_CMD), peer.count(LEFT_INFO)
    peer.publish(MICRO, [[time.time_ns() + i * 1000] + [0.1, 0.2, 0.3, 0, 0, 0, 1] for i in range(20)],
                 period=0.005)
    peer.wait(LEFT_INFO, start_info + 40, timeout=3.0)          # inputs plus steady re-sends
    info_rows = peer.rows(LEFT_INFO, start_info)                 # first, so their commands are in
    cmd_stamps = {r[10] for r in peer.rows(LEFT_CMD, start_cmd)}
    info_stamps = [r[2]["stamp_ns"] for r in info_rows]
    assert len(info_stamps) >= 40
    missing = [s for s in info_stamps[:-2] if s not in cmd_stamps]   # the last few may race the command rows
    assert not missing, f"camera_info stamps with no command of the same stamp: {missing[:3]}"
    assert len(set(info_stamps)) == len(info_stamps)


def test_uncalibrated_camera_has_no_camera_info_and_status_names_the_topic(rig):
    peer, master, _, _ = rig
    import xmlrpc.client
    _, _, (pubs, _, _) = xmlrpc.client.ServerProxy(master.uri).getSystemState("/test")
    topics = dict(pubs)
    assert f"/{NODE}" in topics.get(LEFT_INFO, [])
    assert RIGHT_INFO not in topics
    import json
    s = json.loads(peer.rows(f"/{NODE}/status", max(0, peer.count(f"/{NODE}/status") - 1))[-1][1])
    assert s["objects"]["microscope_left"]["camera_info"] == LEFT_INFO
    assert s["objects"]["microscope_right"]["camera_info"] is None


def test_tf_carries_the_optical_frame_camera_info_names(rig):
    """With tf on, FRAME is a fixed child of the camera's tf frame; composed, it is the OpenCV camera
    pose the calibration chain gives: T_world_cv = T_in · X."""
    peer, _, _, tf = rig
    if not tf:
        pytest.skip("tf2_msgs (python3-tf2-msgs) is not installed")
    T_in = np.eye(4)
    T_in[:3, :3] = Rotation.from_rotvec([0.3, 0.1, -0.2]).as_matrix()
    T_in[:3, 3] = [0.2, -0.1, 0.4]
    start = peer.count("/tf")
    peer.publish(MICRO, [[time.time_ns()] + list(T_in[:3, 3]) + list(Rotation.from_matrix(T_in[:3, :3]).as_quat())])
    want = T_in @ X
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        rows = peer.rows("/tf", start)
        cams = [r for r in rows if r[3] == "microscope_left" and np.allclose(r[4:7], want[:3, 3], atol=1e-9)]
        opts = [r for r in rows if r[2:4] == ["microscope_left", FRAME]]
        if cams and opts:
            break
        time.sleep(0.02)
    assert cams and opts, "no /tf for the camera and its optical frame"

    def T(r):
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat(r[7:11]).as_matrix()
        M[:3, 3] = r[4:7]
        return M

    np.testing.assert_allclose(T(cams[-1]) @ T(opts[-1]), want, atol=1e-9)
