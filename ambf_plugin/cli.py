"""``ambfpp plugin`` and ``ambfpp replay``: added to the ``ambfpp`` command through the
``ambfpp.commands`` entry point (see pyproject.toml), so :mod:`pipelines` never imports this
package. Nothing here imports rospy until a handler runs."""

import math


def _plugin(args):
    if args.plugin_command == "camera-adf":
        from .camera_adf import camera_adf_files
        print(camera_adf_files(args.camera, args.output, name=args.name, near=args.near, far=args.far,
                               parent=args.parent, pose=args.pose, rectified=args.rectified,
                               publish_depth=args.publish_depth, into=args.into, names=args.names))
        return
    if not args.config:
        from pipelines.errors import PluginError
        raise PluginError("ambfpp plugin: give --config scene.yaml (or a subcommand: camera-adf)")
    from .node import run_node
    run_node(args.config, node_name=args.node_name)


def _replay(args):
    from .replay import replay_files
    replay_files(args.tum, topics=args.topic, rate=args.rate, loop=args.loop, frame_id=args.frame_id,
                 hide=args.hide, start_delay=args.start_delay, wait_subscribers=args.wait_subscribers,
                 max_gap_s=None if args.max_gap == float("inf") else args.max_gap)


def _in_range(low, high, what, closed=False):
    """argparse type: a number in (low, high], or [low, high] when ``closed`` (``what`` describes it
    in the message; NaN is never in range)."""
    def parse(text):
        import argparse
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not ((low <= v if closed else low < v) and v <= high):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v
    return parse


#: --max-gap: seconds > 0, or inf (no limit)
_max_gap = _in_range(0.0, math.inf, "seconds > 0 or inf")


def register(sub):
    """Add ``plugin`` and ``replay`` to the ``ambfpp`` subparsers."""
    p = sub.add_parser("plugin", help="the AMBF plugin node (rospy): tracker poses → AMBF objects and cameras")
    p.add_argument("--config", help="scene YAML (see launch_config/README.md)")
    p.add_argument("--node-name", default="ambfpp_plugin", help="ROS node name (default ambfpp_plugin)")
    psub = p.add_subparsers(dest="plugin_command", required=False, metavar="SUBCOMMAND")
    adf = psub.add_parser("camera-adf", help="AMBF camera block (ADF YAML) matching a calibrated camera")
    adf.add_argument("camera", help="camera YAML (ROS camera_calibration), or a stereo YAML (both cameras, "
                     "rectified, with their baseline)")
    adf.add_argument("--name", default=None, help="AMBF camera name (default: the YAML's camera_name)")
    adf.add_argument("--names", nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                     help="stereo YAML: the two AMBF camera names (default: its left_camera / right_camera)")
    adf.add_argument("--into", metavar="ADF", default=None,
                     help="update (or add) the camera block(s) in this ADF in place, e.g. launch_config/adf/world.yaml; "
                          "the rest of the file, comments included, is kept")
    adf.add_argument("--parent", default=None, help="AMBF parent body of the camera (optional)")
    adf.add_argument("--near", type=_in_range(0.0, 1e4, "metres in (0, 1e4]"), default=None, help="near clipping plane, m (default 0.01; with --into: "
                     "the block's own)")
    adf.add_argument("--far", type=_in_range(0.0, 1e4, "metres in (0, 1e4]"), default=None, help="far clipping plane, m (default 10; with --into: "
                     "the block's own)")
    adf.add_argument("--pose", help="transform YAML: the camera's (OpenCV) pose in the parent, T_parent_camera "
                     "(e.g. the hand-eye result; default identity; with --into: the block's own pose)")
    adf.add_argument("--rectified", action="store_true",
                     help="the rectified camera of a stereo pair (intrinsics from P, no distortion)")
    adf.add_argument("--publish-depth", action="store_true", help="also publish depth images")
    adf.add_argument("-o", "--output", help="ADF YAML to write (default: print only)")
    p.set_defaults(func=_plugin)

    r = sub.add_parser("replay", help="publish TUM poses as geometry_msgs/PoseStamped at their recorded rate")
    r.add_argument("tum", nargs="+", help="TUM file(s), one per tool")
    r.add_argument("--topic", nargs="+", required=True, help="topic per TUM file (e.g. /atracsys/Drill/measured_cp)")
    r.add_argument("--rate", type=_in_range(0.0, 1e6, "a speed factor in (0, 1e6]"), default=1.0, help="playback speed factor (default 1)")
    r.add_argument("--loop", action="store_true", help="start again at the end")
    r.add_argument("--frame-id", default="tracker", help="header.frame_id (default tracker)")
    r.add_argument("--hide", nargs=2, type=_in_range(0.0, 1e9, "seconds in [0, 1e9]", closed=True), action="append", metavar=("START_S", "END_S"),
                   help="publish stamp-0 (hidden) poses between these times from the start (repeatable)")
    r.add_argument("--start-delay", type=_in_range(0.0, 3600.0, "seconds in [0, 3600]", closed=True), default=0.5, help="seconds to wait for subscribers (default 0.5)")
    r.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="first wait until every topic has N subscribers (default 0: do not wait)")
    r.add_argument("--max-gap", type=_max_gap, default=5.0, metavar="S",
                   help="refuse files whose poses would be published more than S wall seconds apart "
                        "(default 5; inf: no limit)")
    r.set_defaults(func=_replay)
