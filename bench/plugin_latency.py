#!/usr/bin/env python3
"""Latency and drops of the AMBF plugin node against a raw rospy relay, measured in the same run.

On a private rosmaster, a source process publishes ``--tools`` tools (geometry_msgs/PoseStamped,
one topic each) at ``--rate`` Hz for ``--seconds`` s, as the fusionTrack's ROS bridge does at its
top rate. Two paths are measured with the same source, alternately (``--rounds`` runs each, so a
change of the machine's background load hits both):

* relay: a plain rospy node (own process) that republishes every PoseStamped unchanged, the floor
  of what any rospy node in the middle costs;
* plugin: ``python -m ambf_plugin.node`` (own process) on a scene of ``--tools`` bodies with
  identity transforms, publishing ambf_msgs/RigidBodyCmd on /ambf/env/<tool>/Command.

Each input carries its sequence number in ``pose.position.x`` and its publication time (wall
clock, just before ``publish()``) in ``pose.position.y``; identity transforms carry both through
the plugin exactly. A sink process (own process) timestamps every arrival. Latency = arrival −
publication, first arrival of each sequence number (the plugin's watchdog re-sends are counted
apart); the first ``--warmup`` s are left out of the latency figures, never out of the drop count.

Prints a Markdown table (p50/p99/max in ms, messages sent/received/dropped) and the plugin's added
p99 over the relay. Target: added p99 ≤ 1 ms, zero drops. Queues: the source publishes
synchronously (queue_size=None: STACK.md measured ~100k msg/s that way); the relay subscribes with
an unbounded queue and tcp_nodelay and publishes synchronously; the sink subscribes with an
unbounded queue and tcp_nodelay. The plugin uses its own settings (ambf_plugin.node).
"""

import argparse
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
IN_TOPIC = "/bench/in/tool{}"
RELAY_TOPIC = "/bench/relay/tool{}"
PLUGIN_TOPIC = "/ambf/env/tool{}/Command"
PLUGIN_NODE = "ambfpp_plugin_bench"


# --------------------------------------------------------------------------- roles (child processes)
def role_source(args):
    """Publish the tools at args.rate for args.seconds; print {"sent": [...]} as JSON."""
    import rospy
    from geometry_msgs.msg import PoseStamped
    rospy.init_node("bench_source", anonymous=True, disable_signals=True)
    pubs = [rospy.Publisher(IN_TOPIC.format(i), PoseStamped, queue_size=None, tcp_nodelay=True)
            for i in range(args.tools)]
    deadline = time.monotonic() + 30
    while min(p.get_num_connections() for p in pubs) < 1:
        if time.monotonic() > deadline:
            raise SystemExit("source: nobody subscribed within 30 s")
        time.sleep(0.01)
    time.sleep(0.2)
    msg = PoseStamped()
    msg.header.frame_id = "tracker"
    msg.pose.orientation.w = 1.0
    n_ticks = int(round(args.seconds * args.rate))
    period = 1.0 / args.rate
    start = time.monotonic() + 0.05
    for k in range(n_ticks):
        delay = start + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for i, pub in enumerate(pubs):
            msg.header.stamp = rospy.Time.now()
            msg.pose.position.x = float(k)
            msg.pose.position.z = float(i)
            msg.pose.position.y = time.time() - args.t0
            pub.publish(msg)
    print(json.dumps({"sent": [n_ticks] * args.tools, "wall_s": time.monotonic() - start}), flush=True)


def role_relay(args):
    """Republish every input PoseStamped unchanged (the baseline rospy node)."""
    import rospy
    from geometry_msgs.msg import PoseStamped
    rospy.init_node("bench_relay", anonymous=True)
    pubs = [rospy.Publisher(RELAY_TOPIC.format(i), PoseStamped, queue_size=None, tcp_nodelay=True)
            for i in range(args.tools)]
    for i, pub in enumerate(pubs):
        rospy.Subscriber(IN_TOPIC.format(i), PoseStamped, pub.publish, tcp_nodelay=True)
    rospy.spin()


def role_sink(args):
    """Timestamp every arrival on the path's output topics; on 'stop' (stdin) save them (.npz)."""
    import rospy
    if args.path == "relay":
        from geometry_msgs.msg import PoseStamped as cls
        fmt = RELAY_TOPIC
    else:
        sys.path.insert(0, str(REPO))
        from ambf_plugin.msgs import load
        cls = load().RigidBodyCmd
        fmt = PLUGIN_TOPIC
    rospy.init_node("bench_sink", anonymous=True, disable_signals=True)
    rows = [[] for _ in range(args.tools)]
    t0 = args.t0

    def cb(msg, i):
        now = time.time() - t0
        p = msg.pose.position
        rows[i].append((now, p.x, p.y))

    subs = [rospy.Subscriber(fmt.format(i), cls, cb, callback_args=i, tcp_nodelay=True) for i in range(args.tools)]
    status = []
    if args.path == "plugin":        # the node's own counters: where a lost message was lost
        from std_msgs.msg import String
        rospy.Subscriber(f"/{PLUGIN_NODE}/status", String, lambda m: status.append(m.data))
    print("ready", flush=True)
    while min(s.get_num_connections() for s in subs) < 1:
        time.sleep(0.01)
    print("connected", flush=True)
    sys.stdin.readline()
    data = {f"tool{i}": np.array(r, dtype=np.float64).reshape(-1, 3) for i, r in enumerate(rows)}
    np.savez(args.out, status=np.array(json.dumps([json.loads(x) for x in status])), **data)
    print("saved", flush=True)


# --------------------------------------------------------------------------- orchestration
def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_line(proc, expect, timeout):
    """Read proc's stdout until a line equal to ``expect`` (in a thread, so a hung child times out)."""
    got = threading.Event()

    def read():
        for line in proc.stdout:
            if line.strip() == expect:
                got.set()
                return
    threading.Thread(target=read, daemon=True).start()
    if not got.wait(timeout):
        raise SystemExit(f"bench: no '{expect}' from {proc.args[:4]} within {timeout} s")


def stop(proc, sig=signal.SIGINT, timeout=10):
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_scene(path, tools):
    lines = ["# bench scene: identity transforms, so inputs pass through exactly", "log_period_s: 0", "objects:"]
    for i in range(tools):
        lines += [f"  tool{i}:", "    kind: body", f"    topic: {IN_TOPIC.format(i)}"]
    path.write_text("\n".join(lines) + "\n")


def child(role, args, env, extra=(), **kw):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--role", role, "--tools", str(args.tools),
           "--t0", repr(args.t0), *extra]
    return subprocess.Popen(cmd, env=env, text=True, **kw)


def run_path(path, args, env, work):
    """One measured path: sink, middle node (relay or plugin), source. Returns (sent per tool, arrivals
    per tool (n, 3): arrival s, sequence number, publication s; the plugin's status dicts, [] for the relay)."""
    out = work / f"{path}.npz"
    sink = child("sink", args, env, ["--path", path, "--out", str(out)], stdin=subprocess.PIPE,
                 stdout=subprocess.PIPE)
    middle = None
    try:
        wait_line(sink, "ready", 60)
        if path == "relay":
            middle = child("relay", args, env, stdout=subprocess.DEVNULL)
        else:
            scene = work / "scene.yaml"
            bench_scene(scene, args.tools)
            middle = subprocess.Popen([sys.executable, "-m", "ambf_plugin.node", "--config", str(scene), "--node-name",
                                       PLUGIN_NODE], env=env, cwd=REPO, stdout=subprocess.DEVNULL)
        wait_line(sink, "connected", 60)
        seconds = args.seconds / args.rounds
        source = child("source", args, env, ["--seconds", str(seconds), "--rate", str(args.rate)],
                       stdout=subprocess.PIPE)
        src_out, _ = source.communicate(timeout=seconds + 90)
        if source.returncode:
            raise SystemExit(f"bench: source failed ({source.returncode})")
        sent = json.loads(src_out.strip().splitlines()[-1])["sent"]
        time.sleep(1.0)                    # let the last messages arrive
        sink.stdin.write("stop\n")
        sink.stdin.flush()
        wait_line(sink, "saved", 60)
    finally:
        for p in (middle, sink):
            if p is not None:
                stop(p)
    data = np.load(out)
    return sent, [data[f"tool{i}"] for i in range(args.tools)], json.loads(str(data["status"]))


def path_stats(runs, warmup_s):
    """Drops, duplicates and latency figures (ms) of one path over its runs ((sent, arrivals, status) each)."""
    lat, received, dup = [], 0, 0
    for a in (a for r in runs for a in r[1]):
        seq = a[:, 1].astype(np.int64)
        _, first = np.unique(seq, return_index=True)
        received += first.size
        dup += a.shape[0] - first.size
        f = a[first]
        keep = f[:, 2] >= f[:, 2].min() + warmup_s if f.size else np.zeros(0, bool)
        lat.append((f[keep, 0] - f[keep, 2]) * 1e3)
    lat = np.concatenate(lat) if lat else np.zeros(0)
    total = int(sum(np.sum(r[0]) for r in runs))
    return {"sent": total, "received": received, "dropped": total - received, "duplicates": dup, "n_latency": lat.size,
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}


def orchestrate(args):
    work = Path(tempfile.mkdtemp(prefix="ambfpp-bench-"))
    port = free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               ROS_HOME=str(work / "ros_home"), PYTHONUNBUFFERED="1",
               PYTHONPATH=f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.pop("ROS_NAMESPACE", None)
    master = subprocess.Popen(["rosmaster", "--core", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    results = {}
    try:
        import xmlrpc.client
        deadline = time.monotonic() + 10
        while True:
            try:
                xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"]).getPid("/bench")
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit("bench: rosmaster did not start")
                time.sleep(0.05)
        runs = {"relay": [], "plugin": []}
        for _ in range(args.rounds):      # alternate the paths, so a change of background load hits both
            for path in runs:
                runs[path].append(run_path(path, args, env, work))
        for path, rr in runs.items():
            results[path] = path_stats(rr, args.warmup)
            last = [r[2][-1]["objects"].values() for r in rr if r[2]]
            results[path]["node_received"] = sum(o["received"] for objs in last for o in objs) if last else None
            # the node's own figure: entry of its input callback to the return of publish(), per status window
            windows = [o["latency_ms"]["callback_to_publish"] for r in rr for st in r[2] for o in st["objects"].values()]
            windows = [w for w in windows if w and w["n"] >= 100]
            results[path]["callback"] = ({k: float(np.median([w[k] for w in windows])) for k in ("median", "p99")}
                                         if windows else None)
    finally:
        stop(master)
        shutil.rmtree(work, ignore_errors=True)
    report(args, results)


def report(args, results):
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"# AMBF plugin latency: {args.tools} tools × {args.rate:g} Hz for {args.seconds:g} s per path in "
          f"{args.rounds} alternating run{'s' if args.rounds > 1 else ''} "
          f"({os.cpu_count()} cores, {cpu}, python {platform.python_version()})\n")
    print("| path | sent | received | dropped | re-sent | p50 (ms) | p99 (ms) | max (ms) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    names = {"relay": "raw rospy relay (PoseStamped → PoseStamped)", "plugin": "ambfpp plugin node (→ RigidBodyCmd)"}
    for path, r in results.items():
        print(f"| {names[path]} | {r['sent']} | {r['received']} | {r['dropped']} | {r['duplicates']} | "
              f"{r['p50']:.3f} | {r['p99']:.3f} | {r['max']:.3f} |")
    added = results["plugin"]["p99"] - results["relay"]["p99"]
    ok = added <= 1.0 and results["plugin"]["dropped"] == 0
    print(f"\nadded p99 of the plugin over the relay: {added:+.3f} ms (target ≤ 1 ms); plugin drops: "
          f"{results['plugin']['dropped']} (target 0) — {'met' if ok else 'NOT met'}. Latency = sink arrival − "
          f"source publication (wall clock), first {args.warmup:g} s of each run left out; re-sent = the plugin's "
          f"watchdog repeats of an already delivered pose.")
    cb = results["plugin"]["callback"]
    if cb:
        print(f"Inside the node (its ~status, entry of the input callback to the return of publish()): median "
              f"{cb['median']:.3f} ms, p99 {cb['p99']:.3f} ms (medians over its 1 s status windows).")
    got = results["plugin"]["node_received"]
    if got is not None:
        print(f"The plugin node itself received {got} of {results['plugin']['sent']} inputs (its ~status): "
              f"{results['plugin']['sent'] - got} lost before its callback (subscriber queue), "
              f"{got - results['plugin']['received']} after it (publisher queue or the sink).")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="publishing time per path (default 20)")
    ap.add_argument("--rate", type=float, default=335.0, help="publish rate per tool, Hz (default 335)")
    ap.add_argument("--tools", type=int, default=4, help="number of tools (default 4)")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds of each run left out of the latency figures "
                    "(default 1)")
    ap.add_argument("--rounds", type=int, default=2, help="runs per path, alternating relay and plugin; --seconds "
                    "is split between them (default 2)")
    ap.add_argument("--role", choices=("source", "relay", "sink"), help=argparse.SUPPRESS)
    ap.add_argument("--path", choices=("relay", "plugin"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--t0", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        # rospy warns about every queue_size=None publisher; synchronous publishing is the intent here
        warnings.filterwarnings("ignore", message="The publisher should be created with an explicit keyword")
        {"source": role_source, "relay": role_relay, "sink": role_sink}[args.role](args)
        return
    args.t0 = float(int(time.time()))
    orchestrate(args)


if __name__ == "__main__":
    main()
