"""Synthetic tracker poses (TUM files) that move the sample scene's tools in view, for ``ambfpp replay``.

    python launch_config/adf/make_sample_poses.py --out DIR [--scene launch_config/config/scene.yaml]
        [--duration 10] [--rate 100]

prints one line per file, ``PATH TOPIC``, for ``ambfpp replay PATH... --topic TOPIC... --loop``
(docker/entrypoint.sh does exactly that). What the poses do, in the AMBF world:

* ``drill``: the tip circles the phantom's origin, radius :data:`DRILL_RADIUS_M`, :data:`DRILL_HEIGHT_M`
  above it, tool axis tilted :data:`DRILL_TILT_DEG` from the vertical, one turn per ``duration``;
* ``pointer``: the tip slides to and fro above the phantom, along the phantom's x axis, pointing down;
* ``microscope_left`` (and with it ``microscope_right``, same marker): the left camera looks
  straight down at the phantom from :data:`MICROSCOPE_HEIGHT_M`, swaying a little.

The files hold what the tracker would publish, ``T_tracker_marker``: each desired world pose is
taken back through the object's chain of the scene file (:func:`input_pose`), so the plugin,
applying that chain, commands exactly the desired pose. Stamps start at :data:`T0_S` (nonzero: a
zero stamp means "hidden"). Metres, seconds, quaternions xyzw (TUM).
"""

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ambf_plugin.config import load_scene  # noqa: E402
from pipelines import geometry  # noqa: E402
from pipelines.errors import PluginError  # noqa: E402
from pipelines.io import write_tum  # noqa: E402

DRILL_RADIUS_M = 0.04
DRILL_HEIGHT_M = 0.03
DRILL_TILT_DEG = 20.0
POINTER_HALF_TRAVEL_M = 0.04
POINTER_HEIGHT_M = 0.04          # above the phantom's origin (its box in tracked_bodies.yaml is 4 cm high)
MICROSCOPE_HEIGHT_M = 0.25
MICROSCOPE_SWAY_M = 0.01
T0_S = 1000.0


def input_pose(chain, T_world_obj):
    """The input pose(s) ``T_in`` (N, 4, 4) for which ``chain.world_pose(T_in)`` is ``T_world_obj``.

    chain: :class:`ambf_plugin.chain.PoseChain` with a rigid ``T_pre``; T_world_obj: (4, 4) or
    (N, 4, 4) rigid, AMBF world units. Inverts ``S(scale) · left · T_in · T_post`` (see
    :func:`ambf_plugin.chain.world_pose`). Raises PluginError for an affine ``T_pre``.
    """
    if not chain.pre_is_rigid:
        raise PluginError("make_sample_poses: cannot invert a chain with an affine T_pre")
    T = np.asarray(T_world_obj, dtype=np.float64).reshape(-1, 4, 4)
    left_inv = geometry.invert_transform(chain.left)
    M = np.repeat(np.eye(4)[None], len(T), axis=0)
    M[:, :3, :3] = chain.left_rotation.T @ T[:, :3, :3]
    M[:, :3, 3] = (left_inv[:3, :3] @ (T[:, :3, 3] / chain.scale).T).T + left_inv[:3, 3]
    return M @ geometry.invert_transform(chain.T_post)


def _frame(z_axis, x_hint):
    """Rotation (3, 3) whose z column is ``z_axis`` and whose x column is closest to ``x_hint``."""
    z = np.asarray(z_axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, dtype=np.float64) - z * np.dot(x_hint, z)
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def desired_world_poses(T_world_phantom, times_s, duration_s):
    """Desired AMBF world poses {object name: (N, 4, 4)} at ``times_s`` (s from the start).

    T_world_phantom: (4, 4), the phantom's pose (AMBF units = metres here). The microscope entry
    is the *OpenCV* pose of the left camera (x right, y down, z along the optical axis).
    """
    centre = T_world_phantom[:3, 3]
    phase = 2.0 * np.pi * np.asarray(times_s) / duration_s
    n = len(phase)
    out = {name: np.repeat(np.eye(4)[None], n, axis=0) for name in ("drill", "pointer", "microscope_left")}
    tilt = np.radians(DRILL_TILT_DEG)
    for i, a in enumerate(phase):
        radial = np.array([np.cos(a), np.sin(a), 0.0])
        tip = centre + DRILL_RADIUS_M * radial + [0.0, 0.0, DRILL_HEIGHT_M]
        z_tool = -np.cos(tilt) * np.array([0.0, 0.0, 1.0]) - np.sin(tilt) * radial   # handle leans outwards
        out["drill"][i, :3, :3] = _frame(z_tool, [0.0, 1.0, 0.0] if abs(radial[1]) < 0.9 else [1.0, 0.0, 0.0])
        out["drill"][i, :3, 3] = tip
        x_ph = T_world_phantom[:3, 0]
        out["pointer"][i, :3, :3] = _frame([0.0, 0.0, -1.0], x_ph if abs(x_ph[2]) < 0.9 else [1.0, 0.0, 0.0])
        out["pointer"][i, :3, 3] = centre + POINTER_HALF_TRAVEL_M * np.sin(a) * x_ph + [0.0, 0.0, POINTER_HEIGHT_M]
        out["microscope_left"][i, :3, :3] = _frame([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
        out["microscope_left"][i, :3, 3] = centre + [MICROSCOPE_SWAY_M * np.sin(a), MICROSCOPE_SWAY_M * np.cos(a),
                                                     MICROSCOPE_HEIGHT_M]
    return out


def sample_poses(scene_path, duration_s=10.0, rate_hz=100.0):
    """Tracker-side poses for the tracked objects drill, pointer and microscope_left of a scene.

    scene_path: the plugin's scene YAML (:func:`ambf_plugin.config.load_scene`); it must hold a
    fixed object ``phantom``. duration_s: length of one pass (s); rate_hz: samples per second.
    Returns {topic: (times (N,) s, T_tracker_marker (N, 4, 4) m)} for the objects found.
    """
    if not (duration_s > 0 and rate_hz > 0):
        raise PluginError(f"make_sample_poses: duration and rate must be > 0, got {duration_s} s, {rate_hz} Hz")
    scene = load_scene(scene_path)
    objects = {o.name: o for o in scene.objects}
    if "phantom" not in objects or objects["phantom"].fixed_pose is None:
        raise PluginError(f"{scene_path}: make_sample_poses needs a fixed object 'phantom' (pose: ...)")
    t = np.arange(int(round(duration_s * rate_hz))) / rate_hz
    desired = desired_world_poses(objects["phantom"].fixed_pose, t, duration_s)
    from ambf_plugin.chain import T_OPENCV_AMBFCAM
    out = {}
    for name, T_world in desired.items():
        obj = objects.get(name)
        if obj is None or obj.fixed:
            continue
        if obj.kind == "camera":
            # the chain of an OpenCV camera ends in AMBF's camera frame (T_OPENCV_AMBFCAM appended)
            T_world = T_world @ T_OPENCV_AMBFCAM
        out[obj.topic] = (T0_S + t, input_pose(obj.chain, T_world))
    return out


def write_sample_poses(scene_path, out_dir, duration_s=10.0, rate_hz=100.0):
    """Write one TUM file per topic of :func:`sample_poses` into ``out_dir``; returns [(path, topic)]."""
    written = []
    for topic, (times, T) in sample_poses(scene_path, duration_s, rate_hz).items():
        name = topic.strip("/").replace("/", "_") + ".tum"
        path = write_tum(Path(out_dir) / name, times, T,
                         comment=f"synthetic T_tracker_marker for {topic} (launch_config/adf/make_sample_poses.py)")
        written.append((path, topic))
    return written


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=str(REPO / "launch_config" / "config" / "scene.yaml"),
                   help="plugin scene YAML (default launch_config/config/scene.yaml)")
    p.add_argument("--out", required=True, help="folder for the TUM files")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per pass (default 10)")
    p.add_argument("--rate", type=float, default=100.0, help="samples per second (default 100)")
    args = p.parse_args(argv)
    try:
        for path, topic in write_sample_poses(args.scene, args.out, args.duration, args.rate):
            print(path, topic)
    except Exception as e:  # AmbfppError and OSError: one line, exit status 2
        print(f"make_sample_poses: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
