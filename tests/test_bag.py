"""pipelines.bag: ROS 1 bags written here with rosbags (no ROS) and read back."""

import numpy as np
import pytest

from pipelines import bag, geometry
from pipelines.errors import FileFormatError

rosbags = pytest.importorskip("rosbags")
cv2 = pytest.importorskip("cv2")

from rosbags.rosbag1 import Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS1_NOETIC)


def header(t, frame="cam"):
    sec = int(np.floor(t))
    return TS.types["std_msgs/msg/Header"](seq=0, stamp=TS.types["builtin_interfaces/msg/Time"](
        sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id=frame)


def raw_image(t, img, encoding, step=None, bigendian=False):
    h, w = img.shape[:2]
    data = img.astype(img.dtype.newbyteorder(">" if bigendian else "<")).tobytes()
    row = len(data) // h
    step = step or row
    padded = np.zeros((h, step), np.uint8)
    padded[:, :row] = np.frombuffer(data, np.uint8).reshape(h, row)
    return TS.types["sensor_msgs/msg/Image"](header=header(t), height=h, width=w, encoding=encoding,
                                             is_bigendian=int(bigendian), step=step, data=padded.ravel())


def compressed_image(t, img, fmt):
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img)
    assert ok
    return TS.types["sensor_msgs/msg/CompressedImage"](header=header(t), format=fmt, data=buf.ravel())


def pose_msg(t, T):
    tr, q = geometry.transform_to_pose(T)
    return pose_msg_raw(t, tr, q)


def pose_msg_raw(t, tr, q):
    P = TS.types
    pose = P["geometry_msgs/msg/Pose"](position=P["geometry_msgs/msg/Point"](x=tr[0], y=tr[1], z=tr[2]),
                                       orientation=P["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return P["geometry_msgs/msg/PoseStamped"](header=header(t, "tracker"), pose=pose)


def write_bag(path, messages):
    """messages: (topic, msgtype, message) in bag order; record time = header stamp + 1 ms."""
    with Writer(path) as w:
        conns = {}
        for topic, msgtype, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS)
            stamp = msg.header.stamp
            t_ns = stamp.sec * 10**9 + stamp.nanosec + 10**6
            w.write(conns[topic], t_ns, TS.serialize_ros1(msg, msgtype))
    return path


IMG = "sensor_msgs/msg/Image"
CIMG = "sensor_msgs/msg/CompressedImage"


def test_raw_encodings_row_padding_and_byte_order(tmp_path, rng):
    gray = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    colour = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    rgba = rng.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    deep = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    depth = rng.normal(size=(5, 7)).astype(np.float32)
    t0 = 1_700_000_000.25
    cases = [  # (message, expected image)
        (raw_image(t0, gray, "mono8"), gray),
        (raw_image(t0 + 1, gray, "mono8", step=12), gray),                 # padded rows
        (raw_image(t0 + 2, colour, "bgr8"), colour),
        (raw_image(t0 + 3, colour, "rgb8"), colour[..., ::-1]),          # → BGR
        (raw_image(t0 + 4, rgba, "rgba8"), rgba[..., [2, 1, 0, 3]]),      # → BGRA
        (raw_image(t0 + 5, deep, "mono16", bigendian=True), deep),
        (raw_image(t0 + 6, deep, "16UC1", step=16), deep),
        (raw_image(t0 + 7, depth, "32FC1"), depth),
    ]
    p = write_bag(tmp_path / "raw.bag", [("/cam/image_raw", IMG, m) for m, _ in cases])
    seq = bag.read_images(p, "/cam/image_raw")
    assert len(seq) == len(cases)
    for got, (msg, want) in zip(seq.images, cases):
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got, want)
    assert np.allclose(seq.times, t0 + np.arange(len(cases)), atol=1e-6, rtol=0)
    assert np.allclose(seq.bag_times - seq.times, 1e-3, atol=1e-6)
    assert seq.frame_id == "cam" and seq.encodings[3] == "rgb8"
    assert bag.bag_topics(p) == {"/cam/image_raw": bag.TopicInfo(IMG, len(cases))}


def test_bayer_is_demosaiced_to_bgr(tmp_path):
    mosaic = np.zeros((8, 8), np.uint8)
    mosaic[0::2, 0::2] = 200  # R sites of an RGGB pattern
    p = write_bag(tmp_path / "bayer.bag", [("/c", IMG, raw_image(1.0, mosaic, "bayer_rggb8"))])
    img = bag.read_images(p, "/c").images[0]
    assert img.shape == (8, 8, 3)
    assert np.allclose(img, cv2.cvtColor(mosaic, cv2.COLOR_BayerRGGB2BGR))
    assert img[..., 2].mean() > 4 * img[..., 0].mean()  # red dominates


def test_compressed_png_exact_and_jpeg_close(tmp_path, rng):
    gray = (np.add.outer(np.arange(40), np.arange(60)) * 2 % 256).astype(np.uint8)
    colour = np.dstack([gray, 255 - gray, gray // 2])
    msgs = [("/c/compressed", CIMG, compressed_image(2.0, gray, "png")),
            ("/c/compressed", CIMG, compressed_image(2.5, colour, "bgr8; png compressed bgr8")),
            ("/c/compressed", CIMG, compressed_image(3.0, gray, "jpeg"))]
    p = write_bag(tmp_path / "c.bag", msgs)
    png, png_colour, jpg = list(bag.iter_images(p, "/c/compressed"))
    assert np.array_equal(png.image, gray) and png.t == 2.0 and png.encoding == "png"
    assert np.array_equal(png_colour.image, colour)
    assert jpg.image.shape == gray.shape and np.abs(jpg.image.astype(int) - gray).mean() < 3
    assert [m.t for m in bag.iter_images(p, "/c/compressed", step=2)] == [2.0, 3.0]


def test_poses_skip_hidden_stamp_zero_and_invalid(tmp_path, rng):
    from conftest import random_transform
    Ts = np.array([random_transform(rng) for _ in range(8)])
    msgs, want_t, want_T = [], [], []
    for i, T in enumerate(Ts):
        if i in (2, 5):       # hidden tool: the Atracsys bridge publishes stamp 0
            msgs.append(("/atracsys/Drill/measured_cp", "geometry_msgs/msg/PoseStamped", pose_msg(0.0, T)))
            continue
        t = 100.0 + 0.01 * i
        msgs.append(("/atracsys/Drill/measured_cp", "geometry_msgs/msg/PoseStamped", pose_msg(t, T)))
        want_t.append(t)
        want_T.append(T)
    msgs.append(("/atracsys/Drill/measured_cp", "geometry_msgs/msg/PoseStamped",
                 pose_msg_raw(101.0, [0, 0, 0], [0, 0, 0, 0])))   # zero quaternion: invalid
    p = write_bag(tmp_path / "poses.bag", msgs)
    seq = bag.read_poses(p, "/atracsys/Drill/measured_cp")
    assert seq.n_hidden == 2 and seq.n_messages == 9 and len(seq) == 6
    assert len(seq.invalid) == 1 and "quaternion" in seq.invalid[0][1]
    assert np.allclose(seq.times, want_t, atol=1e-9, rtol=0)
    assert np.allclose(seq.T, want_T, atol=1e-12)
    assert seq.frame_id == "tracker"


def test_bag_errors_name_the_problem(tmp_path):
    p = write_bag(tmp_path / "one.bag", [("/img", IMG, raw_image(1.0, np.zeros((4, 4), np.uint8), "mono8"))])
    with pytest.raises(FileFormatError, match="topic '/nope' is not in the bag \\(topics: /img\\)"):
        bag.read_images(p, "/nope")
    with pytest.raises(FileFormatError, match="has type sensor_msgs/msg/Image, expected geometry_msgs/msg/PoseStamped"):
        bag.read_poses(p, "/img")
    with pytest.raises(FileFormatError, match="no such bag file"):
        bag.bag_topics(tmp_path / "missing.bag")
    (tmp_path / "text.bag").write_text("not a bag\n")
    with pytest.raises(FileFormatError, match="not a readable ROS 1 bag"):
        bag.bag_topics(tmp_path / "text.bag")
    bad = write_bag(tmp_path / "bad.bag", [("/img", IMG, raw_image(1.0, np.zeros((4, 4), np.uint8), "yuv422"))])
    with pytest.raises(FileFormatError, match="encoding 'yuv422' is not handled"):
        bag.read_images(bad, "/img")
    short = raw_image(1.0, np.zeros((4, 4), np.uint8), "mono8")
    short.height = 9  # header claims more rows than the data holds
    with pytest.raises(FileFormatError, match="do not hold the image"):
        bag.read_images(write_bag(tmp_path / "short.bag", [("/img", IMG, short)]), "/img")
