#!/usr/bin/env python3
"""How long ``ambfpp replay`` takes to load 100 000 TUM lines before it can publish, against
numpy's bare ``np.loadtxt`` of the same file (measured in the same run, so machine load hits both).

Each round, in alternating order: baseline ``np.loadtxt(file)`` (parsing only: no checks, no
matrices); ``pipelines.io.read_tum(file, keep_hidden=True)`` (parse + every check + matrices); and
``ambf_plugin.replay.load_replay([file])`` (read_tum + the schedule + the PoseStamped fields: all
that happens before the first message). The file is written by ``write_tum`` (random rigid poses
at 335 Hz, 1 % of them turned into the Atracsys bridge's hidden all-zero lines). Prints seconds
(median and best of the rounds) and the ratio median / baseline median, as Markdown. Target
(issue 13, deliverable 8): load_replay under 0.5 s. Never asserted in tests.
"""

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ambf_plugin.replay import load_replay  # noqa: E402
from pipelines.io import read_tum, write_tum  # noqa: E402

TARGET_S = 0.5


def make_file(path, n, seed=0):
    """A TUM file of ``n`` lines: random rigid poses (m), 335 Hz, 1 % hidden (stamp 0, zeros)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(scale=0.2, size=(n, 3))
    write_tum(path, 1000.0 + np.arange(n) / 335.0, T)
    lines = Path(path).read_text().splitlines()
    body = [i for i, ln in enumerate(lines) if not ln.startswith("#")]
    for i in rng.choice(body, size=n // 100, replace=False):
        lines[i] = "0 0 0 0 0 0 0 0"
    Path(path).write_text("\n".join(lines) + "\n")


def timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=100_000, help="TUM lines (default 100000)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds (default 5)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "poses.tum"
        make_file(path, args.lines)
        cases = {"np.loadtxt (baseline)": lambda: np.loadtxt(path),
                 "read_tum": lambda: read_tum(path, keep_hidden=True),
                 "load_replay": lambda: load_replay([path])}
        plan = load_replay([path])                 # warm-up (imports, page cache) and a sanity check
        assert len(plan.schedule) == args.lines, len(plan.schedule)
        times = {k: [] for k in cases}
        for r in range(args.rounds):
            for k in (list(cases) if r % 2 == 0 else list(cases)[::-1]):
                times[k].append(timed(cases[k]))
    base = statistics.median(times["np.loadtxt (baseline)"])
    print(f"# replay load: {args.lines} TUM lines ({platform.node()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}, {args.rounds} rounds)\n")
    print("| step | median s | best s | ratio to baseline |")
    print("|---|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {statistics.median(v):.3f} | {min(v):.3f} | {statistics.median(v) / base:.2f} |")
    med = statistics.median(times["load_replay"])
    print(f"\nload_replay: {med:.3f} s median (target < {TARGET_S} s: {'met' if med < TARGET_S else 'NOT met'}), "
          f"{med / args.lines * 1e6:.2f} µs per line")


if __name__ == "__main__":
    main()
