"""The scene YAML of the AMBF plugin: which AMBF objects follow which tracker poses, through
which transforms. Parsed and validated here (no rospy), so a bad file stops the node before it
touches ROS, with one line naming the file and the key: ``scene.yaml: objects.drill.T_post.file:
no such file 'tip.yaml' (looked in /path/to)``.

Example::

    world:                                 # optional: tracker → AMBF world registration
      T_world_tracker: world_tracker.yaml  # transform (see "Transforms"); default identity
      scale: 10                            # AMBF units per metre (default 1); see below
    rate_hz: 50                            # steady republish rate of every command (default 50)
    status_rate_hz: 1                      # ~status publish rate (default 1)
    log_period_s: 5                        # period of the rospy.loginfo status lines (default 5; 0: off)
    quaternion_tolerance: 0.001            # max | |q| - 1 | of an input quaternion (default 1e-3)
    future_margin_s: 1.0                   # an input stamped further ahead of the node's clock is refused
    namespace: /ambf/env/                  # AMBF's topic prefix (default /ambf/env/)
    tf: {parent_frame: world}              # optional: also broadcast poses on /tf (or tf: true)
    objects:
      drill:                               # the AMBF object name (a body 'drill' in the ADF)
        kind: body                         # body | camera
        topic: /atracsys/Drill/measured_cp # input topic
        type: PoseStamped                  # PoseStamped (default) | TransformStamped | Pose
        T_post: drill_tip.yaml             # right of the input, e.g. pivot T_marker_tip
      microscope_left:
        kind: camera
        topic: /atracsys/Microscope/measured_cp
        T_post: hand_eye.yaml              # X = T_marker_cam (OpenCV camera frame)
        optical_frame: opencv              # opencv (default) | ambf; see "Cameras"
        calibration: left.yaml             # optional: ROS camera_calibration YAML → camera_info
        camera_info_frame: microscope_left_optical   # frame_id of camera_info (default <tf_frame>_optical)
      stylus:
        kind: body
        topic: /haptic/measured_cp
        T_pre: {file: haptic_tracker.yaml} # affine T_tracker_haptic from register --method affine
      phantom:
        kind: body
        pose: phantom_tracker.yaml         # fixed object: T_tracker_phantom, published continuously

Top-level keys (no others are accepted):

* ``objects`` (required, non-empty mapping): AMBF object name → object (below). A name is a ROS
  name (letters, digits, ``_``, ``/`` between parts; starts with a letter).
* ``world`` (mapping, optional): ``T_world_tracker`` (transform, rigid, default identity) and
  ``scale`` (number in (0, 1000], default 1: AMBF units per metre, 1000 = a world in mm).
* ``rate_hz`` (number > 0, default 50): every object's last good command is re-sent when it has
  not been sent for about one period, so AMBF's 0.5 s watchdog never drops it.
* ``status_rate_hz`` (number > 0, default 1): rate of the ``~status`` topic.
* ``log_period_s`` (number >= 0, default 5): period of the status log lines; 0 disables them.
* ``quaternion_tolerance`` (number in (0, 0.5], default ``pipelines.geometry.QUATERNION_TOL`` =
  1e-3): an input quaternion with | ‖q‖ − 1 | above it is rejected (``non_unit``), within it
  normalised (the upper bound keeps a zero quaternion from ever reaching the division).
* ``future_margin_s`` (number in (0, 3600], default 1): an input whose ``header.stamp`` is more
  than this ahead of the node's clock (``rospy.Time.now()``) is rejected (``future``) and does
  not become the last accepted stamp, so one wild stamp never freezes a tool.
* ``namespace`` (string, default ``/ambf/env/``): prefix of AMBF's command topics.
* ``tf`` (``false`` (default), ``true``, or a mapping ``{parent_frame: NAME}``; ``true`` means
  parent_frame ``world``): broadcast every published command's pose on ``/tf``
  (``tf2_msgs/TFMessage``) as ``parent_frame`` → the object's ``tf_frame``, exactly as commanded
  (AMBF world units: scaled translations; the camera frame converted). Needs Debian's
  ``python3-tf2-msgs``; requesting tf without it is a config error.

Object keys:

* ``kind`` (required): ``body`` — an AMBF rigid body, commanded with ``ambf_msgs/RigidBodyCmd``
  (``cartesian_cmd_type = TYPE_POSITION``) on ``<namespace><name>/Command``; it should be a
  mass-0 (kinematic) body in the ADF, or AMBF's PD controller makes it sag. ``camera`` — an AMBF
  camera, commanded with ``ambf_msgs/CameraCmd`` (``enable_position_controller = true``) on
  ``<namespace>cameras/<name>/Command`` (cameras exist only when AMBF runs with its GUI). AMBF
  applies the pose in the object's parent frame: give tracked objects no parent (the world).
* ``topic``: the input topic. Exactly one of ``topic`` and ``pose``.
* ``type`` (default ``PoseStamped``; only with ``topic``): ``geometry_msgs/PoseStamped``,
  ``TransformStamped`` or ``Pose`` (no header: no hidden / out-of-order checks). Objects that share
  a topic must give the same type.
* ``pose`` (transform, rigid): a fixed object: this pose replaces the input (e.g. the phantom's
  ``T_tracker_phantom`` from ``ambfpp register phantom``); it is published continuously.
* ``T_pre`` (transform, optional, default identity): left of the input. Rigid, or — only here —
  ``similarity`` / ``affine`` (a haptic → tracker registration): then the object's origin is
  mapped by the affine map and its rotation by the nearest rotation of its 3×3 block (see
  :mod:`ambf_plugin.chain`).
* ``T_post`` (transform, rigid, optional, default identity): right of the input.
* ``optical_frame`` (camera only; ``opencv`` (default) | ``ambf``): ``opencv`` means the chain
  ends in an OpenCV camera frame (x right, y down, z forward, as hand-eye calibration gives it);
  the node then appends ``chain.T_OPENCV_AMBFCAM`` so AMBF's camera (looking along −x, z up)
  looks the same way. ``ambf``: the chain already ends in AMBF's camera frame.
* ``command_topic`` (string, optional): replaces the default command topic.
* ``tf_frame`` (string, optional, default the object name): child frame name on /tf.
* ``calibration`` (camera only, optional): a ROS camera_calibration YAML
  (``pipelines.io.read_camera_yaml``; relative to the scene's folder). The node then publishes
  ``sensor_msgs/CameraInfo`` on ``<camera namespace>/camera_info`` (the command topic's folder,
  e.g. ``/ambf/env/cameras/microscope_left/camera_info``) with every command of that camera,
  stamped as the command.
* ``camera_info_frame`` (camera with ``calibration`` only; default ``<tf_frame>_optical``): the
  ``header.frame_id`` of its camera_info: the OpenCV optical frame (x right, y down, z forward).
  With ``tf`` on it is broadcast as a fixed child of ``tf_frame``.

Ranges, checked at load: every transform's translation within
``pipelines.geometry.MAX_ABS_COORDINATE_M`` (1e4 m); an affine ``T_pre`` stretches lengths by at
most ``chain.AFFINE_MAX_GAIN``; a fixed object's world pose within ``scale`` · 1e4 m.

The chain (module :mod:`ambf_plugin.chain`)::

    T_world_obj = S(scale) · T_world_tracker · T_pre · T_input · T_post [· T_OPENCV_AMBFCAM]

``p_world = scale · (T_world_tracker · T_pre · T_input · T_post) origin``: the scale multiplies
translations after the whole chain (all transforms are in metres); rotations are not scaled. So
with ``scale: 10`` a tool 0.1 m from the tracker origin is commanded at 1.0 AMBF units.

Transforms (``T_world_tracker``, ``T_pre``, ``T_post``, ``pose``) take one of these forms:

* ``some.yaml`` — a transform YAML (``pipelines.io.read_transform_yaml``: ``matrix`` =
  T_parent_child, ``units`` m or mm, ``transform_type``); relative paths are resolved against the
  scene file's folder;
* ``{file: some.yaml, inverse: true}`` — the same, inverted when ``inverse`` is true (default false);
* ``{matrix: [[...] x4], units: mm, inverse: false, transform_type: rigid}`` — inline 4×4
  (row-major, translation in ``units``, default ``m``; ``transform_type`` default ``rigid``,
  ``affine`` / ``similarity`` only for ``T_pre``);
* ``{translation: [x, y, z], quaternion_xyzw: [x, y, z, w], units: m, inverse: false}`` — inline
  rigid (either key may be left out: zero / identity).

The document is checked declaratively first (:data:`SCENE_SPEC`, built with
:mod:`pipelines.io.spec`: known keys, types, ranges, name patterns; deeply nested or binary
files are refused by the loader); what a spec cannot say (exactly one of ``topic`` and ``pose``,
transforms and their files, shared topics) is checked after. Every error (unknown key, wrong
type, missing or unreadable file, non-rigid or NaN matrix, affine where rigid is needed) raises
:class:`ConfigError`.
"""

import importlib.util
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from pipelines import geometry
from pipelines.errors import AmbfppError, FileFormatError, GeometryError
from pipelines.io import UNIT_SCALE, CameraModel, read_camera_yaml, read_transform_yaml, read_yaml_mapping
from pipelines.io.spec import AnyOf, Array, Bool, Choice, Key, MapOf, Mapping, Number, SpecError, String

from .chain import MAX_SCALE, T_OPENCV_AMBFCAM, check_output, make_chain, world_pose

TOP_KEYS = ("objects", "world", "rate_hz", "status_rate_hz", "log_period_s", "quaternion_tolerance",
            "future_margin_s", "namespace", "tf")
WORLD_KEYS = ("T_world_tracker", "scale")
OBJECT_KEYS = ("kind", "topic", "type", "pose", "T_pre", "T_post", "optical_frame", "command_topic", "tf_frame",
               "calibration", "camera_info_frame")
TRANSFORM_KEYS = ("file", "inverse", "matrix", "translation", "quaternion_xyzw", "units", "transform_type")
TF_KEYS = ("parent_frame",)
KINDS = ("body", "camera")
INPUT_TYPES = ("PoseStamped", "TransformStamped", "Pose")
OPTICAL_FRAMES = ("opencv", "ambf")
DEFAULTS = {"rate_hz": 50.0, "status_rate_hz": 1.0, "log_period_s": 5.0,
            "quaternion_tolerance": geometry.QUATERNION_TOL, "future_margin_s": 1.0, "namespace": "/ambf/env/"}
#: largest quaternion_tolerance: beyond 0.5 a quaternion of norm ~0 (all zeros) could pass and be divided by
MAX_QUATERNION_TOLERANCE = 0.5
#: largest future_margin_s (s): a tracker clock an hour ahead is not a margin but a wrong clock
MAX_FUTURE_MARGIN_S = 3600.0
TF_DEFAULT_PARENT = "world"
#: a ROS graph name: parts of letters, digits and '_' (each starting with a letter) joined by '/'
_NAME = r"[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*"
NAME_RE = re.compile(rf"^{_NAME}$")
TOPIC_RE = re.compile(rf"^[/~]?{_NAME}$")
NAMESPACE_RE = re.compile(rf"^/({_NAME}/)?$")

_TOPIC = String(TOPIC_RE, "a ROS topic name")
#: a transform: a file path, or a mapping of the forms in the module docstring
TRANSFORM_SPEC = AnyOf(
    String(what="a file path", nonempty=True),
    Mapping({"file": String(what="a file path", nonempty=True), "inverse": Bool(), "matrix": Array((4, 4)),
             "translation": Array((3,)), "quaternion_xyzw": Array((4,)), "units": Choice(*UNIT_SCALE),
             "transform_type": Choice("rigid", "similarity", "affine")}),
    pick=lambda v: 0 if isinstance(v, str) else 1)
OBJECT_SPEC = Mapping({"kind": Key(Choice(*KINDS), required=True, what=" or ".join(KINDS)), "topic": _TOPIC,
                       "type": Choice(*INPUT_TYPES), "pose": TRANSFORM_SPEC, "T_pre": TRANSFORM_SPEC,
                       "T_post": TRANSFORM_SPEC, "optical_frame": Choice(*OPTICAL_FRAMES), "command_topic": _TOPIC,
                       "tf_frame": String(TOPIC_RE, "a frame name"),
                       "calibration": String(what="a camera calibration YAML path", nonempty=True),
                       "camera_info_frame": String(TOPIC_RE, "a frame name")})
#: the declarative spec of a scene YAML (keys in the module docstring)
SCENE_SPEC = Mapping({
    "objects": Key(MapOf(OBJECT_SPEC, key=String(NAME_RE, "an AMBF object name (letters, digits, '_', '/')"),
                         min_size=1, what="a mapping of AMBF objects"),
                   required=True, what="AMBF object name → kind, topic or pose, ..."),
    "world": Key(Mapping({"T_world_tracker": TRANSFORM_SPEC, "scale": Key(Number(minimum=0.0), default=1.0)}),
                 default={"scale": 1.0}),
    "rate_hz": Key(Number(minimum=0.0), default=DEFAULTS["rate_hz"]),
    "status_rate_hz": Key(Number(minimum=0.0), default=DEFAULTS["status_rate_hz"]),
    "log_period_s": Key(Number(minimum=0.0, inclusive=True), default=DEFAULTS["log_period_s"]),
    "quaternion_tolerance": Key(Number(minimum=0.0), default=DEFAULTS["quaternion_tolerance"]),
    "future_margin_s": Key(Number(minimum=0.0), default=DEFAULTS["future_margin_s"]),
    "namespace": Key(String(NAMESPACE_RE, "a namespace that starts and ends with '/' (e.g. /ambf/env/)"),
                     default=DEFAULTS["namespace"]),
    "tf": Key(AnyOf(Bool(), Mapping({"parent_frame": String(TOPIC_RE, "a frame name")}),
                    pick=lambda v: 1 if isinstance(v, dict) else 0), default=False),
})


class ConfigError(AmbfppError):
    """A scene YAML that cannot drive the plugin; the message names the file and the key path."""

    def __init__(self, path, key, message):
        self.path, self.key = str(path), key
        super().__init__(f"{path}: {key}: {message}" if key else f"{path}: {message}")


@dataclass(frozen=True)
class ObjectConfig:
    """One AMBF object: ``name``, ``kind`` (body|camera), ``topic`` and ``input_type`` (None for a
    fixed object), ``command_topic``, ``chain`` (:class:`~ambf_plugin.chain.PoseChain`, the camera
    frame conversion included), ``fixed_pose`` (4×4 world pose in AMBF units for a fixed object,
    else None), ``tf_frame``, ``sources`` (key → where each transform came from), and for a
    camera with a ``calibration``: ``camera_model`` (:class:`pipelines.io.CameraModel`, pixels),
    ``camera_info_topic`` (``<camera namespace>/camera_info``) and ``camera_info_frame``."""

    name: str
    kind: str
    topic: object
    input_type: object
    command_topic: str
    chain: object
    fixed_pose: object = None
    tf_frame: str = ""
    sources: dict = field(default_factory=dict)
    camera_model: Optional[CameraModel] = None
    camera_info_topic: Optional[str] = None
    camera_info_frame: Optional[str] = None

    @property
    def fixed(self):
        return self.topic is None


@dataclass(frozen=True)
class SceneConfig:
    """A validated scene: ``objects`` (tuple of :class:`ObjectConfig`), rates, tolerance,
    ``future_margin_s`` (s an input stamp may lead the node's clock), the tf parent frame (None:
    no tf), ``T_world_tracker`` (4×4, m), ``scale`` and the file's ``path``."""

    path: str
    objects: tuple
    rate_hz: float
    status_rate_hz: float
    log_period_s: float
    quaternion_tolerance: float
    namespace: str
    tf_parent: object
    T_world_tracker: np.ndarray
    scale: float
    future_margin_s: float = DEFAULTS["future_margin_s"]

    @property
    def topics(self):
        """{input topic: input type} of the tracked objects."""
        return {o.topic: o.input_type for o in self.objects if not o.fixed}


def tf_available():
    """True when Debian's tf2_msgs (python3-tf2-msgs) is importable."""
    try:
        return importlib.util.find_spec("tf2_msgs") is not None
    except (ImportError, ValueError):
        return False


# --------------------------------------------------------------------------- checks
def _join(key, sub):
    return f"{key}.{sub}" if key else sub


def _check(path, spec, value, key=""):
    """``spec.check(value, key)`` with a SpecError turned into a ConfigError naming the file."""
    try:
        return spec.check(value, key)
    except SpecError as e:
        raise ConfigError(path, e.key or None, e.message) from None


# --------------------------------------------------------------------------- transforms
@dataclass(frozen=True)
class TransformSpec:
    """A transform read from a scene: ``matrix`` (4×4, metres, already inverted if asked),
    ``transform_type`` (rigid|similarity|affine) and ``source`` (file path or 'inline')."""

    matrix: np.ndarray
    transform_type: str = "rigid"
    source: str = "inline"


def read_transform_spec(path, key, spec, base=None, allow_affine=False):
    """Read one transform of a scene (forms in the module docstring).

    path: the scene file (for messages); key: its key path (e.g. 'objects.drill.T_post'); spec: the
    YAML value; base: folder for relative file paths (default: the scene file's folder);
    allow_affine: accept similarity/affine (only T_pre). Returns a :class:`TransformSpec`.
    Raises :class:`ConfigError` naming the file and the key.
    """
    base = Path(path).parent if base is None else Path(base)
    spec = _check(path, TRANSFORM_SPEC, spec, key)
    if isinstance(spec, str):
        spec, file_key = {"file": spec}, key
    else:
        file_key = _join(key, "file")
    inverse = spec.get("inverse", False)
    if "file" in spec:
        extra = [k for k in spec if k not in ("file", "inverse")]
        if extra:
            raise ConfigError(path, _join(key, extra[0]), "not allowed with 'file' (the file holds the transform)")
        M, ttype, source = _transform_file(path, file_key, spec["file"], base)
    else:
        M, ttype = _transform_inline(path, key, spec)
        source = "inline"
    if ttype != "rigid" and not allow_affine:
        raise ConfigError(path, file_key if "file" in spec else key,
                          f"{'an' if ttype == 'affine' else 'a'} {ttype} transform is allowed only as T_pre; "
                          "this link must be rigid"
                          + (" (give the world's scale with world.scale)" if "T_world_tracker" in key else ""))
    if inverse:
        M = _invert(path, key, M, ttype)
    where = file_key if "file" in spec else _join(key, "matrix" if "matrix" in spec else "translation")
    if np.abs(M[:3, 3]).max() > geometry.MAX_ABS_COORDINATE_M:
        raise ConfigError(path, where, f"translation {np.abs(M[:3, 3]).max():.6g} m is beyond "
                                       f"{geometry.MAX_ABS_COORDINATE_M:g} m (physically impossible; wrong units?)")
    return TransformSpec(matrix=M, transform_type=ttype, source=source)


def _transform_file(path, key, name, base):
    p = Path(name).expanduser()
    full = p if p.is_absolute() else base / p
    if not full.is_file():
        raise ConfigError(path, key, f"no such file '{name}' (looked in {full.parent.resolve()})")
    try:
        rec = read_transform_yaml(full)
    except FileFormatError as e:
        raise ConfigError(path, key, str(e)) from None
    return rec.matrix, rec.transform_type, str(full)


def _transform_inline(path, key, spec):
    has_matrix = "matrix" in spec
    has_pose = "translation" in spec or "quaternion_xyzw" in spec
    if has_matrix == has_pose:
        raise ConfigError(path, key, "give one of: a file path, 'file', 'matrix', or 'translation'/'quaternion_xyzw'")
    units = spec.get("units", "m")
    ttype = spec.get("transform_type", "rigid")
    if has_matrix:
        M = spec["matrix"].copy()
        where = _join(key, "matrix")
    else:
        if ttype != "rigid":
            raise ConfigError(path, _join(key, "transform_type"), "translation/quaternion_xyzw give a rigid transform")
        t = spec.get("translation", np.zeros(3))
        q = spec.get("quaternion_xyzw", np.array([0.0, 0.0, 0.0, 1.0]))
        try:
            M = geometry.pose_to_transform(t, q)
        except GeometryError as e:
            raise ConfigError(path, _join(key, "quaternion_xyzw"), _strip(str(e), "quaternion_xyzw")) from None
        where = _join(key, "translation")
    M[:3, 3] *= UNIT_SCALE[units]
    try:
        if ttype == "rigid":
            M = geometry.check_transform(M, name="matrix")
        elif np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
            raise GeometryError(f"matrix: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    except GeometryError as e:
        raise ConfigError(path, where, _strip(str(e), "matrix")) from None
    return M, ttype


def _strip(message, name):
    """A geometry message without the leading name the key path already says."""
    for lead in (name + ": ", name + " "):
        if message.startswith(lead):
            return message[len(lead):]
    return message


def _invert(path, key, M, ttype):
    if ttype == "rigid":
        return geometry.invert_transform(M)
    if abs(np.linalg.det(M[:3, :3])) < 1e-12:
        raise ConfigError(path, _join(key, "inverse"), "the affine map is singular and cannot be inverted")
    return np.linalg.inv(M)


# --------------------------------------------------------------------------- objects
def _object(path, key, name, doc, world, scale, namespace):
    """One checked ``objects.<name>`` entry (``doc`` has passed :data:`OBJECT_SPEC`)."""
    kind = doc["kind"]
    if ("topic" in doc) == ("pose" in doc):
        raise ConfigError(path, key, "give exactly one of 'topic' (a tracked object) and 'pose' (a fixed object)")
    if "pose" in doc and "type" in doc:
        raise ConfigError(path, _join(key, "type"), "a fixed object (pose) has no input type")
    for camera_key, what in (("optical_frame", "an optical frame"), ("calibration", "a calibration"),
                             ("camera_info_frame", "a camera_info frame")):
        if kind != "camera" and camera_key in doc:
            raise ConfigError(path, _join(key, camera_key), f"only a camera has {what}")
    if "camera_info_frame" in doc and "calibration" not in doc:
        raise ConfigError(path, _join(key, "camera_info_frame"), "needs 'calibration' (the camera_info it names)")
    sources = {}
    specs = {}
    for link in ("T_pre", "T_post", "pose"):
        if link in doc:
            s = read_transform_spec(path, _join(key, link), doc[link], allow_affine=(link == "T_pre"))
            specs[link], sources[link] = s.matrix, s.source
    T_post = specs.get("T_post", np.eye(4))
    if kind == "camera" and doc.get("optical_frame", "opencv") == "opencv":
        T_post = T_post @ T_OPENCV_AMBFCAM
    try:
        chain = make_chain(world, scale, specs.get("T_pre"), T_post)
    except GeometryError as e:
        raise ConfigError(path, key, str(e)) from None
    default_cmd = f"{namespace}{'cameras/' if kind == 'camera' else ''}{name}/Command"
    command_topic = _check(path, _TOPIC, doc.get("command_topic", default_cmd), _join(key, "command_topic"))
    tf_frame = _check(path, String(TOPIC_RE, "a frame name"), doc.get("tf_frame", name), _join(key, "tf_frame"))
    if "topic" in doc:
        topic = doc["topic"]
        input_type = doc.get("type", "PoseStamped")
        fixed_pose = None
    else:
        topic = input_type = None
        fixed_pose = world_pose(chain, specs["pose"])
        pose = geometry.transform_to_pose(fixed_pose)
        problem = check_output(pose[0].tolist(), pose[1].tolist(), chain.output_limit)
        if problem:
            raise ConfigError(path, _join(key, "pose"), problem)
    camera = {}
    if "calibration" in doc:
        camera["camera_model"], sources["calibration"] = _calibration(path, _join(key, "calibration"),
                                                                      doc["calibration"])
        camera["camera_info_topic"] = command_topic.rsplit("/", 1)[0] + "/camera_info"
        camera["camera_info_frame"] = _check(path, String(TOPIC_RE, "a frame name"),
                                             doc.get("camera_info_frame", f"{tf_frame}_optical"),
                                             _join(key, "camera_info_frame"))
    return ObjectConfig(name=name, kind=kind, topic=topic, input_type=input_type, command_topic=command_topic,
                        chain=chain, fixed_pose=fixed_pose, tf_frame=tf_frame, sources=sources, **camera)


def _calibration(path, key, name):
    """(CameraModel, resolved path) of a camera's ``calibration`` (relative to the scene's folder)."""
    p = Path(name).expanduser()
    full = p if p.is_absolute() else Path(path).parent / p
    if not full.is_file():
        raise ConfigError(path, key, f"no such file '{name}' (looked in {full.parent.resolve()})")
    try:
        return read_camera_yaml(full), str(full)
    except FileFormatError as e:
        raise ConfigError(path, key, str(e)) from None


def _tf_parent(path, value):
    """The tf parent frame of a checked ``tf`` value (False: no tf)."""
    if value is False:
        return None
    parent = TF_DEFAULT_PARENT if value is True else value.get("parent_frame", TF_DEFAULT_PARENT)
    if not tf_available():
        raise ConfigError(path, "tf", "broadcasting on /tf needs tf2_msgs (Debian package python3-tf2-msgs), "
                                      "which is not installed; install it or set tf: false")
    return parent


def load_scene(path):
    """Read and validate a scene YAML (keys in the module docstring).

    path: the scene file. Returns a :class:`SceneConfig`; relative transform paths are resolved
    against the scene file's folder. Raises :class:`ConfigError` (file and key path in the
    message) on any problem.
    """
    try:
        doc = read_yaml_mapping(path, "keys objects, world, rate_hz, ...")
    except FileFormatError as e:
        where = f"{path}:{e.line}" if e.line is not None else str(path)
        text = str(e)
        raise ConfigError(where, None, text[len(where) + 2:] if text.startswith(where + ": ") else text) from None
    for key in ("world", "tf"):                    # `world:` / `tf:` left empty mean their defaults
        if key in doc and doc[key] is None:
            del doc[key]
    doc = _check(path, SCENE_SPEC, doc)
    world_doc = doc["world"]
    W = np.eye(4)
    if "T_world_tracker" in world_doc:
        W = read_transform_spec(path, "world.T_world_tracker", world_doc["T_world_tracker"]).matrix
    scale = world_doc.get("scale", 1.0)
    if scale > MAX_SCALE:
        raise ConfigError(path, "world.scale", f"must be <= {MAX_SCALE:g} (AMBF units per metre; 1000 = a world in "
                                               f"millimetres), got {scale:g}")
    if doc["quaternion_tolerance"] > MAX_QUATERNION_TOLERANCE:
        raise ConfigError(path, "quaternion_tolerance", f"must be <= {MAX_QUATERNION_TOLERANCE:g} (a larger tolerance "
                                                        f"lets a near-zero quaternion through), got "
                                                        f"{doc['quaternion_tolerance']:g}")
    if doc["future_margin_s"] > MAX_FUTURE_MARGIN_S:
        raise ConfigError(path, "future_margin_s", f"must be <= {MAX_FUTURE_MARGIN_S:g} s, got {doc['future_margin_s']:g}")
    rates = {k: doc[k] for k in ("rate_hz", "status_rate_hz", "log_period_s", "quaternion_tolerance")}
    namespace = doc["namespace"]
    tf_parent = _tf_parent(path, doc["tf"])
    objects_doc = doc["objects"]
    objects = tuple(_object(path, f"objects.{name}", name, o, W, scale, namespace) for name, o in objects_doc.items())
    _check_unique(path, objects)
    return SceneConfig(path=str(path), objects=objects, rate_hz=rates["rate_hz"],
                       status_rate_hz=rates["status_rate_hz"], log_period_s=rates["log_period_s"],
                       quaternion_tolerance=rates["quaternion_tolerance"], namespace=namespace, tf_parent=tf_parent,
                       T_world_tracker=W, scale=scale, future_margin_s=doc["future_margin_s"])


def _check_unique(path, objects):
    """Two objects may share an input topic only with the same type, and never a command topic."""
    types, commands, infos = {}, {}, {}
    for o in objects:
        if o.camera_info_topic is not None:
            if o.camera_info_topic in infos:
                raise ConfigError(path, f"objects.{o.name}.command_topic",
                                  f"its camera_info topic {o.camera_info_topic} is already used by "
                                  f"objects.{infos[o.camera_info_topic]}")
            infos[o.camera_info_topic] = o.name
        if o.command_topic in commands:
            raise ConfigError(path, f"objects.{o.name}.command_topic",
                              f"{o.command_topic} is already commanded by objects.{commands[o.command_topic]}")
        commands[o.command_topic] = o.name
        if o.fixed:
            continue
        if o.topic in types and types[o.topic][0] != o.input_type:
            other, otype = types[o.topic][1], types[o.topic][0]
            raise ConfigError(path, f"objects.{o.name}.type",
                              f"{o.input_type} on {o.topic}, but objects.{other} reads it as {otype}")
        types.setdefault(o.topic, (o.input_type, o.name))
