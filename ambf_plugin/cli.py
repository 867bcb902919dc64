"""``ambfpp plugin``, ``ambfpp replay`` and ``ambfpp capture``: added to the ``ambfpp`` command through the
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


def _int_at_least(low):
    """argparse type: an integer >= low."""
    def parse(text):
        import argparse
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v < low or v > 10 ** 9:
            raise argparse.ArgumentTypeError(f"expected an integer in {low}…{10 ** 9}, got {text!r}")
        return v
    return parse


def _capture(args):
    from pipelines.errors import PluginError
    if args.capture_command == "publish":
        from .capture import publish_transform
        frames = args.frames or (None, None)
        publish_transform(args.transform, *frames)
        return
    if args.capture_command == "pivot":
        if args.bag:
            if args.record:
                raise PluginError("capture pivot: --record is for live capture, not with --bag")
            from .capture import pivot_from_bag
            pivot_from_bag(args.bag, args.tracker, args.output, method=args.method, tool_frame=args.tool_frame)
        else:
            from .capture import capture_pivot_live
            capture_pivot_live(args.tracker, args.output, duration_s=args.duration, method=args.method,
                               tool_frame=args.tool_frame, record=args.record)
        return
    settings = dict(group_size=args.group_size, n_samples=args.samples, still_mm=args.still_mm, window_s=args.window_s,
                    stale_s=args.stale_s, max_wait_s=args.max_wait_s, method=args.method, tip_offset=args.tip_offset,
                    haptic_tip_offset=args.haptic_tip_offset, count=args.count)
    outs = [p for p in (args.transform, args.record) if p]
    if len({str(p) for p in outs + [args.output]}) != len(outs) + 1:
        raise PluginError("capture pairs: -o, --transform and --record must be different files")
    if args.bag:
        if args.tf_static or args.record or args.enter:
            raise PluginError("capture pairs --bag: the trigger comes from the bag (--button); --enter, --record "
                              "and --tf-static are for live capture")
        from .capture import capture_pairs_bag
        capture_pairs_bag(args.bag, args.haptic, args.tracker, args.button, args.output, button_index=args.button_index,
                          transform=args.transform, frames=tuple(args.frames), **settings)
        return
    from .capture import capture_pairs_live
    capture_pairs_live(args.haptic, args.tracker, args.output, button=args.button, enter=args.enter,
                       button_index=args.button_index, transform=args.transform, frames=tuple(args.frames),
                       tf_static=args.tf_static, record=args.record, **settings)


def _register_capture(sub):
    """``ambfpp capture pairs | pivot | publish``."""
    c = sub.add_parser("capture", help="live capture of haptic–tracker point pairs, the stylus tip offset, "
                                       "publishing the fit on /tf_static")
    csub = c.add_subparsers(dest="capture_command", required=True, metavar="SUBCOMMAND")
    pr = csub.add_parser("pairs", help="touch, press, hold still: paired haptic/tracker points → pairs CSV "
                                       "(and the running fit)")
    pr.add_argument("--haptic", required=True, metavar="TOPIC", help="haptic stylus tip, geometry_msgs/PoseStamped "
                    "(haptic base frame)")
    pr.add_argument("--tracker", required=True, metavar="TOPIC", help="tracker marker on the stylus, "
                    "geometry_msgs/PoseStamped (tracker frame)")
    trig = pr.add_mutually_exclusive_group(required=True)
    trig.add_argument("--button", metavar="TOPIC", help="trigger: sensor_msgs/Joy (button --button-index) or "
                      "std_msgs/Bool; a rising edge captures")
    trig.add_argument("--enter", action="store_true", help="trigger: the Enter key (live only)")
    pr.add_argument("--button-index", type=_int_at_least(0), default=0, help="Joy button (default 0)")
    pr.add_argument("-o", "--output", required=True, help="pairs CSV to write (rewritten after every pair)")
    pr.add_argument("--group-size", type=_int_at_least(1), default=6, help="touches per group (default 6); "
                    "'n' + Enter starts a new group early")
    pr.add_argument("--samples", type=_int_at_least(1), default=10, metavar="N",
                    help="samples of each stream averaged per point (default 10)")
    pr.add_argument("--still-mm", type=_in_range(0.0, 1e3, "mm in (0, 1000]"), default=0.05,
                    help="still: RMS distance of the positions from their mean over the window below this (default 0.05 mm)")
    pr.add_argument("--window-s", type=_in_range(0.0, 60.0, "seconds in (0, 60]"), default=0.3,
                    help="stillness window after the trigger (default 0.3 s)")
    pr.add_argument("--stale-s", type=_in_range(0.0, 3600.0, "seconds in (0, 3600]"), default=0.5,
                    help="a stream silent this long is stale; captures are refused until it is back (default 0.5 s)")
    pr.add_argument("--max-wait-s", type=_in_range(0.0, 3600.0, "seconds in (0, 3600]"), default=10.0,
                    help="drop a trigger not still within this (default 10 s)")
    pr.add_argument("--tip-offset", metavar="YAML", help="T_marker_tip (capture pivot / calibrate pivot): tracker "
                    "points are the stylus tip, not the marker")
    pr.add_argument("--haptic-tip-offset", metavar="YAML", help="the same on the haptic side, if its pose is not "
                    "at the tip")
    pr.add_argument("--method", default="affine", help="running fit and --transform: affine (default), rigid, "
                    "horn, similarity (see 'register points')")
    pr.add_argument("--transform", metavar="YAML", help="write the fit T_PARENT_CHILD (the plugin's T_pre) "
                    "after every pair, with its error report")
    pr.add_argument("--frames", nargs=2, metavar=("PARENT", "CHILD"), default=("tracker", "haptic"),
                    help="frames of --transform (default tracker haptic)")
    pr.add_argument("--tf-static", nargs=2, metavar=("PARENT", "CHILD"),
                    help="publish the fit on /tf_static (latched) after every pair")
    pr.add_argument("--count", type=_int_at_least(1), default=None, help="stop after this many pairs")
    pr.add_argument("--bag", help="capture offline from a ROS 1 bag (topics and trigger from it; no ROS needed)")
    pr.add_argument("--record", metavar="BAG", help="record every message received (with its arrival time) "
                    "to this bag: --bag on it captures the same pairs")
    pr.set_defaults(func=_capture)

    pv = csub.add_parser("pivot", help="stylus tip offset from the tracker marker pivoting about the tip "
                                       "(robust pivot calibration) → T_marker_tip YAML")
    pv.add_argument("--tracker", required=True, metavar="TOPIC", help="tracker marker, geometry_msgs/PoseStamped")
    pv.add_argument("-o", "--output", required=True, help="transform YAML T_marker_tip to write")
    pv.add_argument("--duration", type=_in_range(0.0, 3600.0, "seconds in (0, 3600]"), default=None,
                    help="seconds to collect (default: until Enter, q or Ctrl-C)")
    pv.add_argument("--method", choices=["robust", "algebraic", "sphere", "ransac"], default="robust",
                    help="pivot calibration method (default robust, as 'calibrate pivot')")
    pv.add_argument("--tool-frame", default="marker", help="name of the marker frame (default marker)")
    pv.add_argument("--bag", help="take the poses from a ROS 1 bag instead")
    pv.add_argument("--record", metavar="BAG", help="record the poses received to this bag")
    pv.set_defaults(func=_capture)

    pb = csub.add_parser("publish", help="keep a transform YAML published on /tf_static (latched) until Ctrl-C")
    pb.add_argument("transform", help="transform YAML (e.g. capture pairs --transform)")
    pb.add_argument("--frames", nargs=2, metavar=("PARENT", "CHILD"), help="frame names (default: the YAML's)")
    pb.set_defaults(func=_capture)


def register(sub):
    """Add ``plugin``, ``replay`` and ``capture`` to the ``ambfpp`` subparsers."""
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

    _register_capture(sub)
