#!/usr/bin/env python3
"""The demo's figures and its run time: ``ambfpp demo`` run in a fresh temporary folder on the
cached sample session (the session is generated first when it is not cached, and that time is
printed separately), then its report printed whole: the accuracy summary, every stage's error
against the ground truth and its predicted σ, and the haptic → tracker table the README quotes.
Prints seconds and Markdown; nothing is asserted.
"""

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    ambfpp = [sys.executable, "-m", "pipelines.cli"]
    sys.path.insert(0, str(REPO))
    from pipelines.samples.demo import load_generator
    t0 = time.perf_counter()
    load_generator().ensure_sample_session()          # generated here when it is not cached
    generation = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo"
        t0 = time.perf_counter()
        run = subprocess.run([*ambfpp, "demo", "--out", str(out)], cwd=REPO, env=env, text=True,
                             capture_output=True)
        seconds = time.perf_counter() - t0
        if run.returncode != 0:
            sys.stderr.write(run.stdout + run.stderr)
            return run.returncode
        print(f"# ambfpp demo ({platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()})\n")
        print(f"demo wall time: {seconds:.1f} s with the sample session cached "
              f"(making sure it was there: {generation:.1f} s)\n")
        print((out / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
