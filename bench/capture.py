#!/usr/bin/env python3
"""Live-capture accuracy on the simulated haptic + tracker rig (pipelines.samples.capture_rig):
per-group error of a 12 × 6 capture with and without the tip-offset correction against what the
noise alone predicts, and the corrected ratio over 20 seeded rigs. Prints Markdown (the README's
"Live capture" table); nothing is asserted."""

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.samples.capture_rig import main  # noqa: E402

if __name__ == "__main__":
    with tempfile.TemporaryDirectory(prefix="ambfpp-bench-capture-") as tmp:
        sys.exit(main(["--out", tmp, "--seeds", "20"]))
