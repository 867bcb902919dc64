#!/usr/bin/env python3
"""Start-up time of the ``ambfpp`` command against the bare scientific-Python start.

Each round runs, in a rotating order so that load from other processes hits them alike:

- baseline: ``python -c "import numpy, scipy.spatial.transform"`` (the floor of any command that
  touches :mod:`pipelines.geometry`);
- ``ambfpp --help``;
- ``ambfpp calibrate pivot <57 real poses> -o <tmp>/tip.yaml`` (scikit-surgery's pointer poses,
  ``../shared/data/pivot_sksurgery/poses.tum``; skipped when the file is absent).

Every figure is wall-clock seconds of a fresh process (``subprocess.run``, output discarded),
median over the rounds; the ratios are command median / baseline median of the same run. Targets
(issue 11, deliverable 5): ``--help`` ≤ 1.3×, pivot ≤ 1.5×. ``--importtime`` also prints the
modules each command imports beyond the baseline, slowest first (``python -X importtime``).
Prints Markdown. Never asserted in tests.
"""

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
POSES = REPO.parent / "shared" / "data" / "pivot_sksurgery" / "poses.tum"
TARGETS = {"ambfpp --help": 1.3, "ambfpp calibrate pivot (57 poses)": 1.5}


def ambfpp_command():
    """The installed console script beside this interpreter, else ``python -c`` on the entry point."""
    exe = Path(sys.executable).with_name("ambfpp")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("ambfpp")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from pipelines.cli import main; sys.exit(main())"]


def commands(tmp):
    amb = ambfpp_command()
    cmds = {"baseline: import numpy, scipy.spatial.transform":
            [sys.executable, "-c", "import numpy, scipy.spatial.transform"],
            "ambfpp --help": amb + ["--help"]}
    if POSES.is_file():
        cmds["ambfpp calibrate pivot (57 poses)"] = amb + ["calibrate", "pivot", str(POSES), "-o",
                                                           str(Path(tmp) / "tip.yaml")]
    return cmds


def time_once(cmd, env):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=REPO)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr.decode(errors='replace')}")
    return dt


def import_profile(cmd, env, top):
    """Modules a command imports beyond the baseline's: (self µs, cumulative µs, name), slowest first."""
    def load(c):
        if Path(c[0]).name == "ambfpp" and c[0] != sys.executable:     # the console script: run it with -X
            c = [sys.executable, "-X", "importtime", c[0], *c[1:]]
        else:
            c = [c[0], "-X", "importtime", *c[1:]]
        err = subprocess.run(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=REPO).stderr
        out = {}
        for line in err.decode(errors="replace").splitlines():
            if line.startswith("import time:") and "self [us]" not in line:
                s, cum, name = line[len("import time:"):].split("|")
                out[name.strip()] = (int(s), int(cum))
        return out
    base = load([sys.executable, "-c", "import numpy, scipy.spatial.transform"])
    mods = load(cmd)
    extra = sorted(((v[0], v[1], k) for k, v in mods.items() if k not in base), reverse=True)
    return extra[:top], sum(e[0] for e in extra), len(extra)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15, help="runs of each command (default 15)")
    ap.add_argument("--importtime", action="store_true", help="also list the imports beyond the baseline")
    ap.add_argument("--top", type=int, default=15, help="imports listed per command (default 15)")
    args = ap.parse_args(argv)
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONDONTWRITEBYTECODE="1")
    with tempfile.TemporaryDirectory() as tmp:
        cmds = commands(tmp)
        names = list(cmds)
        for name in names:                       # warm the file cache and the .pyc files once
            time_once(cmds[name], dict(env, PYTHONDONTWRITEBYTECODE=""))
        times = {n: [] for n in names}
        for r in range(args.rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for name in order:
                times[name].append(time_once(cmds[name], env))
        print(f"# ambfpp start-up (python {platform.python_version()}, {os.cpu_count()} CPUs, "
              f"{args.rounds} rounds, rotating order)\n")
        base = statistics.median(times[names[0]])
        print("| command | median s | min s | max s | ratio to baseline | target |")
        print("|---|---:|---:|---:|---:|---|")
        for name in names:
            t = times[name]
            med = statistics.median(t)
            target = TARGETS.get(name)
            verdict = "" if target is None else f"≤ {target}×: {'met' if med / base <= target else 'NOT met'}"
            print(f"| {name} | {med:.3f} | {min(t):.3f} | {max(t):.3f} | {med / base:.2f} | {verdict} |")
        if not POSES.is_file():
            print(f"\n(pivot command skipped: {POSES} is absent)")
        if args.importtime:
            for name in names[1:]:
                extra, total, n = import_profile(cmds[name], env, args.top)
                print(f"\n## imports of `{name}` beyond the baseline: {n} modules, {total / 1e3:.1f} ms self time\n")
                print("| self ms | cumulative ms | module |")
                print("|---:|---:|---|")
                for s, cum, mod in extra:
                    print(f"| {s / 1e3:.1f} | {cum / 1e3:.1f} | {mod} |")


if __name__ == "__main__":
    main()
