"""ROS bags read with ``rosbags``' AnyReader (no ROS installation needed): a ROS 1 ``.bag`` file
or a ROS 2 bag folder (``metadata.yaml`` with its ``.db3`` / ``.mcap`` files; a ``.db3`` or
``.mcap`` path is read through its folder when the metadata lies beside it).

* Image topics (``sensor_msgs/Image``, ``sensor_msgs/CompressedImage``) → numpy images with their
  header stamps (:func:`iter_images`, :func:`read_images`). Images come out in OpenCV's layout:
  (H, W) for one channel, (H, W, 3) **BGR** or (H, W, 4) BGRA for colour; dtype uint8, uint16
  or float32 as the encoding says (host byte order). Bayer images are demosaiced to BGR.
* Pose topics (``geometry_msgs/PoseStamped``) → times (N,) s and poses (N, 4, 4) metres
  (:func:`read_poses`). A message whose header stamp is 0 means "tool not visible" (the
  Atracsys bridge behaviour): it is skipped and counted, never used as a pose.

Times are header stamps in float64 seconds; the bag's own record times are kept beside them.
A missing file, a file that is not a bag, a ROS 2 file without its metadata, an absent topic, a
topic of another type or a bag damaged part way raises one :class:`FileFormatError` naming the
bag (never a rosbags traceback).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import FileFormatError, GeometryError
from .base import is_plain_name

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped",)

#: raw encodings: name → (numpy dtype, channels, OpenCV conversion to BGR or None)
_ENCODINGS = {
    "mono8": ("u1", 1, None), "8UC1": ("u1", 1, None), "mono16": ("u2", 1, None), "16UC1": ("u2", 1, None),
    "bgr8": ("u1", 3, None), "8UC3": ("u1", 3, None), "rgb8": ("u1", 3, "COLOR_RGB2BGR"),
    "bgra8": ("u1", 4, None), "8UC4": ("u1", 4, None), "rgba8": ("u1", 4, "COLOR_RGBA2BGRA"),
    "bgr16": ("u2", 3, None), "rgb16": ("u2", 3, "COLOR_RGB2BGR"), "32FC1": ("f4", 1, None),
    "bayer_rggb8": ("u1", 1, "COLOR_BayerRGGB2BGR"), "bayer_bggr8": ("u1", 1, "COLOR_BayerBGGR2BGR"),
    "bayer_gbrg8": ("u1", 1, "COLOR_BayerGBRG2BGR"), "bayer_grbg8": ("u1", 1, "COLOR_BayerGRBG2BGR"),
}


@dataclass
class TopicInfo:
    """A topic of a bag: message type (rosbags name, e.g. ``sensor_msgs/msg/Image``) and count."""

    msgtype: str
    count: int


@dataclass
class StampedImage:
    """One image message: ``t`` header stamp (s), ``image`` (see the module docstring),
    ``frame_id``, ``encoding`` (raw encoding or compressed format), ``bag_time`` record time (s)."""

    t: float
    image: np.ndarray
    frame_id: str
    encoding: str
    bag_time: float


@dataclass
class ImageSequence:
    """All images of one topic: ``times`` (N,) header stamps (s), ``images`` list of N arrays,
    ``frame_id``, ``encodings`` (N,) and ``bag_times`` (N,) record times (s)."""

    times: np.ndarray
    images: list
    frame_id: str
    encodings: list
    bag_times: np.ndarray

    def __len__(self):
        return len(self.images)


@dataclass
class PoseSequence:
    """The visible poses of a PoseStamped topic: ``times`` (N,) header stamps (s), ``T`` (N, 4, 4)
    metres (``T_frame_id_tool``), ``frame_id``; ``n_hidden``: messages with stamp 0 (tool not
    visible) left out; ``invalid``: (bag time, reason) of messages left out because their pose
    was not valid (NaN, non-unit quaternion); ``n_messages``: all messages on the topic."""

    times: np.ndarray
    T: np.ndarray
    frame_id: str
    n_hidden: int
    n_messages: int
    invalid: list = field(default_factory=list)

    def __len__(self):
        return len(self.times)


def _typestore(ros2=False):
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)


def _bag_target(path):
    """The path AnyReader opens for ``path`` (a ROS 1 ``.bag`` file, or the folder of a ROS 2
    bag), or FileFormatError saying why there is none."""
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise FileFormatError(path, None, "a folder without metadata.yaml: not a ROS 2 bag "
                                              "(a ROS 1 bag is one .bag file)")
        return path
    if not path.is_file():
        raise FileFormatError(path, None, "no such bag file")
    if path.suffix.lower() in (".db3", ".mcap"):
        if (path.parent / "metadata.yaml").is_file():
            return path.parent
        raise FileFormatError(path, None, f"a ROS 2 {path.suffix} file without its metadata.yaml: give the bag's "
                                          "folder (the one holding metadata.yaml and this file)")
    try:
        with open(path, "rb") as f:
            magic = f.read(13)
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None
    if magic != b"#ROSBAG V2.0\n":
        raise FileFormatError(path, None, "not a readable ROS 1 bag (no '#ROSBAG V2.0' header) nor a ROS 2 bag "
                                          "folder")
    if path.suffix != ".bag":
        raise FileFormatError(path, None, "a ROS 1 bag file must be named *.bag")
    return path


def _open(path):
    """An open rosbags ``AnyReader`` of a ROS 1 bag or a ROS 2 bag folder; every failure is
    one FileFormatError naming the bag."""
    from rosbags.highlevel import AnyReader
    path = Path(path)
    target = _bag_target(path)
    ros2 = target.is_dir()
    try:
        reader = AnyReader([target], default_typestore=_typestore(ros2))
        reader.open()
    except Exception as e:                       # AnyReaderError, and what a damaged index raises
        kind = "ROS 2" if ros2 else "ROS 1"
        raise FileFormatError(path, None, f"not a readable {kind} bag ({_reason(e)})") from None
    return reader


def _reason(e):
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def bag_topics(path):
    """Topics of a bag: topic → :class:`TopicInfo` (message type, message count)."""
    reader = _open(path)
    try:
        out = {}
        for c in reader.connections:
            info = out.setdefault(c.topic, TopicInfo(c.msgtype, 0))
            info.count += c.msgcount
        return out
    finally:
        reader.close()


def bag_messages(path, topics):
    """Yield (topic, msgtype, bag time s, deserialised message) of several topics interleaved in
    record order. topics: topic → the message types allowed on it (e.g. ``("geometry_msgs/msg/
    PoseStamped",)``); a topic missing from the bag or of another type raises FileFormatError. A bag
    that turns out damaged part way (a bad chunk, a truncated file, a message that does not
    deserialise) raises one FileFormatError naming the bag and how far it got."""
    reader = _open(path)
    try:
        by_topic = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        conns = []
        for topic, allowed in topics.items():
            cs = by_topic.get(topic)
            if not cs:
                raise FileFormatError(path, None, f"topic {topic!r} is not in the bag (topics: "
                                                  f"{', '.join(sorted(by_topic)) or 'none'})")
            bad = {c.msgtype for c in cs} - set(allowed)
            if bad:
                raise FileFormatError(path, None, f"topic {topic!r} has type {', '.join(sorted(bad))}, "
                                      f"expected {' or '.join(allowed)}")
            conns += cs
        n = 0
        it = reader.messages(connections=conns)
        while True:
            try:
                item = next(it, None)
                if item is None:
                    break
                conn, stamp_ns, raw = item
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:               # rosbags ReaderError / AnyReaderError, struct, zlib, lz4 ...
                where = f"{conns[0].topic} " if len(topics) == 1 else ""
                raise FileFormatError(path, None, f"damaged bag: {where}message {n + 1} cannot be read "
                                                  f"({_reason(e)})") from None
            n += 1
            yield conn.topic, conn.msgtype, stamp_ns * 1e-9, msg
    finally:
        reader.close()


def _messages(path, topic, allowed):
    """Yield (msgtype, bag time s, deserialised message) of one topic (see :func:`bag_messages`)."""
    for _, msgtype, t, msg in bag_messages(path, {topic: allowed}):
        yield msgtype, t, msg


def stamp_seconds(header):
    """Header stamp as float64 seconds."""
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def decode_image_message(msg, msgtype):
    """A deserialised ``sensor_msgs/Image`` or ``CompressedImage`` → (numpy image, encoding).

    Raw images honour ``step`` (row padding) and ``is_bigendian``; the encodings handled are
    those of :data:`_ENCODINGS` (mono8/16, bgr8, rgb8, bgra8, rgba8, 8UC1/3/4, 16UC1, bgr16,
    rgb16, 32FC1, bayer_*8). Compressed images are decoded with ``cv2.imdecode`` (JPEG, PNG, …);
    ``compressedDepth`` is not handled. Raises ValueError on an unknown encoding or a data size
    that does not fit the header.
    """
    import cv2
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype == "sensor_msgs/msg/CompressedImage":
        if "compressedDepth" in msg.format:
            raise ValueError(f"compressed format {msg.format!r} (compressedDepth) is not handled")
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"compressed image ({msg.format!r}, {data.size} bytes) does not decode")
        return img, msg.format
    enc = msg.encoding
    if enc not in _ENCODINGS:
        raise ValueError(f"image encoding {enc!r} is not handled (known: {', '.join(_ENCODINGS)})")
    kind, channels, conversion = _ENCODINGS[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w = int(msg.height), int(msg.width)
    row = w * channels * dtype.itemsize
    if msg.step < row or data.size < h * msg.step:
        raise ValueError(f"{enc} {w}×{h}: step {msg.step} and {data.size} data bytes do not hold the image")
    rows = data[:h * msg.step].reshape(h, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape((h, w) if channels == 1 else (h, w, channels))
    img = img.astype(dtype.newbyteorder("="), copy=False)
    if conversion is not None:
        img = cv2.cvtColor(img, getattr(cv2, conversion))
    return img, enc


def iter_images(path, topic, step=1):
    """Yield :class:`StampedImage` for every ``step``-th message of an image topic, in bag
    order. A message that does not decode raises FileFormatError naming its stamp."""
    if int(step) < 1:
        raise ValueError(f"step must be ≥ 1, got {step}")
    for k, (msgtype, bag_time, msg) in enumerate(_messages(path, topic, IMAGE_TYPES)):
        if k % int(step):
            continue
        t = stamp_seconds(msg.header)
        try:
            img, enc = decode_image_message(msg, msgtype)
        except ValueError as e:
            raise FileFormatError(path, None, f"{topic} message at {t:.6f} s: {e}") from None
        yield StampedImage(t=t, image=img, frame_id=msg.header.frame_id, encoding=enc, bag_time=bag_time)


def read_images(path, topic, step=1):
    """All (every ``step``-th) images of an image topic as an :class:`ImageSequence`."""
    items = list(iter_images(path, topic, step))
    return ImageSequence(times=np.array([m.t for m in items]), images=[m.image for m in items],
                         frame_id=items[0].frame_id if items else "", encodings=[m.encoding for m in items],
                         bag_times=np.array([m.bag_time for m in items]))


def read_poses(path, topic):
    """Visible poses of a ``geometry_msgs/PoseStamped`` topic as a :class:`PoseSequence`.

    Messages with header stamp 0 (tool hidden) are skipped and counted in ``n_hidden``; a
    message whose position or quaternion is not finite or whose quaternion is not unit
    (|‖q‖ − 1| above :data:`pipelines.geometry.QUATERNION_TOL`) is skipped and listed in
    ``invalid``. Poses keep bag order.
    """
    times, poses, invalid = [], [], []
    n_hidden = n = 0
    frame_id = ""
    for _, bag_time, msg in _messages(path, topic, POSE_TYPES):
        n += 1
        if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
            n_hidden += 1
            continue
        p, q = msg.pose.position, msg.pose.orientation
        try:
            T = geometry.pose_to_transform([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
            if not np.all(np.isfinite(T)):
                raise GeometryError("position is not finite")
        except GeometryError as e:
            invalid.append((bag_time, str(e)))
            continue
        frame_id = frame_id or msg.header.frame_id
        times.append(stamp_seconds(msg.header))
        poses.append(T)
    return PoseSequence(times=np.array(times, dtype=np.float64), T=np.array(poses).reshape(-1, 4, 4),
                        frame_id=frame_id, n_hidden=n_hidden, n_messages=n, invalid=invalid)


def tool_name(topic):
    """File stem for a pose topic: ``/atracsys/Drill/measured_cp`` → ``Drill`` (the Atracsys
    bridge's layout), any other topic → its names joined by ``_`` (``/a/b`` → ``a_b``)."""
    parts = [p for p in topic.split("/") if p]
    if len(parts) == 3 and parts[0] == "atracsys" and parts[2] == "measured_cp":
        return parts[1]
    return "_".join(parts) or "topic"


@dataclass
class PoseExport:
    """What :func:`export_poses` wrote: per topic (path, :class:`PoseSequence`)."""

    files: dict
    #: per topic, what was changed to give a TUM file in time order ('' when nothing)
    notes: dict = field(default_factory=dict)

    def summary(self):
        return "\n".join(f"{topic}: {len(seq)} poses, {seq.n_hidden} hidden, {len(seq.invalid)} invalid → "
                         f"{path or 'no visible pose, not written'}"
                         + (f" ({self.notes[topic]})" if self.notes.get(topic) else "")
                         for topic, (path, seq) in self.files.items())


def export_poses(path, out_dir, topics=None):
    """Write every ``geometry_msgs/PoseStamped`` topic of a bag (or ``topics``) as a TUM file.

    path: ROS 1 bag; out_dir: folder (created); topics: list of topic names (default: all pose
    topics). Each topic goes to ``out_dir/<tool_name(topic)>.tum``: header stamps (s, the
    tracker's clock), metres, T_frame_id_tool; hidden (stamp 0) and invalid messages are left out
    and counted in the file's comment; poses recorded out of stamp order are sorted by stamp and
    a repeated stamp keeps its first pose (TUM files are in strictly increasing time order), both
    said in the comment and the summary; a topic with no visible pose writes no file. Returns
    :class:`PoseExport`. Raises FileFormatError when
    the bag holds no pose topic, or a named topic is missing, not PoseStamped or without a
    visible pose (then nothing is written; with ``topics`` None such a topic is only noted).
    """
    from .tum import write_tum
    info = bag_topics(path)
    named = topics is not None
    if topics is None:
        topics = sorted(t for t, i in info.items() if i.msgtype in POSE_TYPES)
        if not topics:
            raise FileFormatError(path, None, "no geometry_msgs/PoseStamped topic in the bag "
                                  f"(topics: {', '.join(sorted(info)) or 'none'})")
    names = {}
    for t in topics:
        n = tool_name(t)
        if n in names:
            raise FileFormatError(path, None, f"topics {names[n]} and {t} would both be written to {n}.tum")
        names[n] = t
        if not is_plain_name(n):
            raise FileFormatError(path, None, f"topic {t}: the file name {n!r} it would give is not a plain name")
    seqs = {t: read_poses(path, t) for t in names.values()}
    if named:                                 # a topic asked for by name must give poses
        for t, seq in seqs.items():
            if len(seq) == 0:
                raise FileFormatError(path, None, f"topic {t}: no visible pose to export ({seq.n_messages} messages: "
                                      f"{seq.n_hidden} hidden (stamp 0), {len(seq.invalid)} invalid); the tool was "
                                      "never seen")
    out, files, notes = Path(out_dir), {}, {}
    for n, t in names.items():
        seq = seqs[t]
        order = np.argsort(seq.times, kind="stable")
        keep = np.r_[True, np.diff(seq.times[order]) > 0] if len(order) else np.zeros(0, bool)
        late = seq.times[1:] < np.maximum.accumulate(seq.times)[:-1] if len(order) else np.zeros(0, bool)
        n_moved, n_repeated = int(np.count_nonzero(late)), int((~keep).sum())
        fixes = ", ".join(x for x in (f"{n_moved} out of stamp order, sorted" if n_moved else "",
                                      f"{n_repeated} repeated stamps dropped" if n_repeated else "") if x)
        notes[t] = fixes
        note = (f"{t} from {Path(path).name}: frame {seq.frame_id or '?'}, {len(seq)} visible of "
                f"{seq.n_messages} messages ({seq.n_hidden} hidden, {len(seq.invalid)} invalid left out"
                + (f"; {fixes}" if fixes else "") + ")")
        if len(seq) == 0:                     # hidden throughout: no file (a TUM needs a pose)
            files[t] = (None, seq)
            continue
        idx = order[keep]
        files[t] = (write_tum(out / f"{n}.tum", seq.times[idx], seq.T[idx], comment=note), seq)
    return PoseExport(files, notes)
