"""A small window for the desktop (VNC) display: the plugin's status, or a title and a preview.

``python -m ambf_plugin.status_view [--status-topic /ambfpp_plugin/status] [--image preview.png]
[--title TEXT] [--no-ros]``

* When a ROS master answers (and ``--no-ros`` is not given) it subscribes to the plugin node's
  ``~status`` topic (``std_msgs/String``, one JSON object; schema in :mod:`ambf_plugin.node`) and
  shows one row per object: input and output rates, accepted / received, hidden and rejected
  counts, the last rejection and the last commanded position.
* Otherwise it shows the title, a line saying why there is no status, and the preview image
  (PNG or GIF, read by Tk itself) when one is given, or the text :data:`NO_AMBF_TEXT`.
  While no master answers it looks for one again every :data:`MASTER_RETRY_S` seconds.

It never needs ROS to start: rospy is imported only when a master is looked for, and a missing
rospy, a missing master or an unreadable image become text in the window. The banner and the
accent stripe use fixed colours (:data:`BANNER_RGB`, :data:`ACCENT_RGB`) so that a screenshot of
the remote desktop can be checked for them (tests/test_desktop.py).

Tk comes from Debian's ``python3-tk`` (the checkout's ``.venv`` sees it through
``--system-site-packages``); it is imported in :func:`main` only, so the formatting functions
here import without it.
"""

import argparse
import json
import sys
import threading
import time
from dataclasses import dataclass

#: banner background (R, G, B), 0-255: a saturated purple that neither noVNC's pages nor
#: openbox's default theme use
BANNER_RGB = (123, 44, 191)
#: accent stripe under the banner (R, G, B): amber
ACCENT_RGB = (244, 161, 0)
#: window background
BODY_RGB = (245, 245, 240)
#: text shown when there is neither status nor preview image
NO_AMBF_TEXT = "AMBF++ \u2014 no AMBF in this container"
#: seconds between two looks for a ROS master while none answers
MASTER_RETRY_S = 5.0
#: seconds between two refreshes of the window
REFRESH_S = 0.5
#: a status older than this (s) is shown as stale
STALE_S = 3.0
#: the status counters summed in the "rejected" column (everything refused but "hidden")
REJECTED_KEYS = ("nan", "non_unit", "future", "out_of_order", "rejected_output")


def _hex(rgb):
    return "#%02x%02x%02x" % tuple(rgb)


@dataclass
class StatusText:
    """What the window shows for one status message: ``header`` (one line: node, uptime, master)
    and ``rows`` (one line per object, fixed-width columns, first row the column titles)."""

    header: str
    rows: list


def _num(v, fmt, width):
    return ("-" if v is None else format(v, fmt)).rjust(width)


def format_status(status):
    """Lines for the plugin's status JSON.

    status: the dict the plugin node publishes on ``~status`` (see :mod:`ambf_plugin.node`):
    ``node``, ``uptime_s``, ``master`` {up, restarts}, ``objects`` {name: {kind, input_hz,
    output_hz, received, accepted, hidden, nan, non_unit, future, out_of_order, rejected_output,
    last_reject, position}}; the "rejected" column sums :data:`REJECTED_KEYS`.
    Missing keys are shown as ``-``. Returns :class:`StatusText`; rates in Hz, positions in AMBF
    world units (metres unless the scene sets a scale).
    """
    master = status.get("master") or {}
    header = (f"{status.get('node', '?')}   up {_num(status.get('uptime_s'), '.0f', 1).strip()} s   "
              f"master {'up' if master.get('up', True) else 'DOWN'}"
              + (f", {master['restarts']} restart(s)" if master.get("restarts") else ""))
    rows = [f"{'object':<18}{'kind':<7}{'in Hz':>7}{'out Hz':>8}{'accepted':>10}{'hidden':>8}"
            f"{'rejected':>9}  {'position':<26}reject"]
    for name, o in sorted((status.get("objects") or {}).items()):
        rejected = sum(int(o.get(k) or 0) for k in REJECTED_KEYS)
        pos = o.get("position")
        pos_text = "-" if not pos else "(" + ", ".join(f"{v:.3f}" for v in pos) + ")"
        reject = o.get("last_reject") or {}
        rows.append(f"{name[:17]:<18}{str(o.get('kind', '?'))[:6]:<7}{_num(o.get('input_hz'), '.1f', 7)}"
                    f"{_num(o.get('output_hz'), '.1f', 8)}"
                    f"{_num(o.get('accepted'), 'd', 10)}{_num(o.get('hidden'), 'd', 8)}{rejected:>9d}  "
                    f"{pos_text:<26}{reject.get('reason', '')}")
    return StatusText(header, rows)


class StatusFeed:
    """The latest status JSON from a ROS topic, received in rospy's thread.

    ``topic``: the status topic; ``use_ros``: False never touches ROS. ``poll()`` (called from
    the window's timer) looks for a master every ``retry_s`` seconds until one answers, then
    starts the rospy node (once; rospy cannot be restarted in a process). ``latest`` is
    (wall time received, dict) or None; ``reason`` says why there is no status.
    """

    def __init__(self, topic, use_ros=True, retry_s=MASTER_RETRY_S):
        self.topic, self.use_ros, self.retry_s = topic, use_ros, retry_s
        self.latest = None
        self.reason = "ROS not used (--no-ros)" if not use_ros else "looking for a ROS master"
        self._lock = threading.Lock()
        self._subscribed = False
        self._next_try = 0.0

    def poll(self):
        """Try to subscribe if it is time; returns (age_s or None, status dict or None)."""
        if self.use_ros and not self._subscribed and time.monotonic() >= self._next_try:
            self._next_try = time.monotonic() + self.retry_s
            self._try_subscribe()
        with self._lock:
            if self.latest is None:
                return None, None
            t, s = self.latest
        return time.time() - t, s

    def _try_subscribe(self):
        try:
            import rosgraph
            import rospy
            from std_msgs.msg import String
        except ImportError as e:
            self.reason, self.use_ros = f"rospy is not importable ({e})", False
            return
        if not rosgraph.is_master_online():
            self.reason = f"no ROS master at {rosgraph.get_master_uri()} (looking again every {self.retry_s:g} s)"
            return
        rospy.init_node("ambfpp_status_view", anonymous=True, disable_signals=True)
        rospy.Subscriber(self.topic, String, self._on_message, queue_size=1)
        self._subscribed = True
        self.reason = f"waiting for {self.topic}"

    def _on_message(self, msg):
        try:
            status = json.loads(msg.data)
        except ValueError as e:
            self.reason = f"{self.topic}: not JSON ({e})"
            return
        with self._lock:
            self.latest = (time.time(), status)


class StatusWindow:
    """The Tk window: banner (title), accent stripe, a header line and a body (status rows, the
    preview image, or :data:`NO_AMBF_TEXT`). ``tk`` is the tkinter module, ``feed`` a
    :class:`StatusFeed`, ``image`` a PNG/GIF path or None."""

    def __init__(self, tk, feed, title="AMBF++", image=None, geometry=None):
        self.tk, self.feed = tk, feed
        self.root = tk.Tk(className="ambfpp-status")
        self.root.title(title)
        self.root.geometry(geometry or default_geometry(self.root.winfo_screenwidth(), self.root.winfo_screenheight()))
        self.root.configure(background=_hex(BODY_RGB))
        self.mono = ("DejaVu Sans Mono", 11)
        banner = tk.Label(self.root, text=title, anchor="w", padx=16, pady=10, font=("DejaVu Sans", 20, "bold"),
                          background=_hex(BANNER_RGB), foreground="white")
        banner.pack(fill="x")
        tk.Frame(self.root, height=12, background=_hex(ACCENT_RGB)).pack(fill="x")
        self.header = tk.Label(self.root, anchor="w", justify="left", padx=16, pady=6, font=("DejaVu Sans", 12),
                               background=_hex(BODY_RGB))
        self.header.pack(fill="x")
        self.body = tk.Label(self.root, anchor="nw", justify="left", padx=16, pady=6, font=self.mono,
                             background=_hex(BODY_RGB))
        self.body.pack(fill="both", expand=True)
        self.photo, image_error = self._load_image(image)
        self.image_note = image_error or (f"preview: {image}" if image else "")
        self.refresh()

    def _load_image(self, path):
        """(PhotoImage or None, error text or ''); large images are shrunk by an integer factor."""
        if not path:
            return None, ""
        try:
            photo = self.tk.PhotoImage(file=str(path))
        except self.tk.TclError as e:
            return None, f"preview {path}: {e}"
        factor = max(1, -(-photo.width() // 860), -(-photo.height() // 360))
        return (photo.subsample(factor) if factor > 1 else photo), ""

    def refresh(self):
        age, status = self.feed.poll()
        if status is not None:
            text = format_status(status)
            stale = f"   (STALE: last status {age:.0f} s ago)" if age > STALE_S else ""
            self.header.configure(text=text.header + stale)
            self.body.configure(text="\n".join(text.rows), image="", font=self.mono)
        else:
            self.header.configure(text=self.feed.reason + (f"\n{self.image_note}" if self.image_note else ""))
            if self.photo is not None:
                self.body.configure(image=self.photo, text="")
            else:
                self.body.configure(text=NO_AMBF_TEXT, image="", font=("DejaVu Sans", 16))
        self.root.after(int(REFRESH_S * 1000), self.refresh)

    def run(self):
        self.root.mainloop()


def default_geometry(screen_w, screen_h, width=1060, height=480, margin=40):
    """Tk geometry ``WxH+X+Y``: ``width`` x ``height`` px at (margin, margin), shrunk to fit a
    ``screen_w`` x ``screen_h`` screen with the same margin on the other side."""
    w = max(200, min(width, screen_w - 2 * margin))
    h = max(150, min(height, screen_h - 2 * margin))
    return f"{w}x{h}+{margin}+{margin}"


def build_parser():
    p = argparse.ArgumentParser(prog="python -m ambf_plugin.status_view",
                                description="AMBF++ status window: plugin status, or a title and a preview image")
    p.add_argument("--status-topic", default="/ambfpp_plugin/status",
                   help="the plugin's status topic (default /ambfpp_plugin/status)")
    p.add_argument("--image", help="preview image (PNG or GIF) shown while there is no status")
    p.add_argument("--title", default="AMBF++", help="window and banner title (default AMBF++)")
    p.add_argument("--no-ros", action="store_true", help="never look for a ROS master")
    p.add_argument("--geometry", help="Tk window geometry WxH+X+Y (default 1060x480+40+40, shrunk to fit the screen)")
    return p


def main(argv=None):
    """Open the window (needs $DISPLAY and python3-tk); returns the exit status (2: no Tk or
    no display, with one line on stderr)."""
    args = build_parser().parse_args(argv)
    try:
        import tkinter as tk
    except ImportError as e:
        print(f"status_view: error: tkinter is not importable ({e}); install Debian's python3-tk", file=sys.stderr)
        return 2
    feed = StatusFeed(args.status_topic, use_ros=not args.no_ros)
    try:
        window = StatusWindow(tk, feed, title=args.title, image=args.image, geometry=args.geometry)
    except tk.TclError as e:
        print(f"status_view: error: cannot open the window ({e}); is DISPLAY set?", file=sys.stderr)
        return 2
    try:
        window.run()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
