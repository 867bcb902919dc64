#!/usr/bin/env python3
"""Make the haptic → tracker sample (68 groups × 6 paired points with known ground truth).

The generator and the files it made live in the package, :mod:`pipelines.samples.haptic_tracker`
and ``pipelines/samples/data/haptic_tracker/`` (package data, so that an installed ``ambfpp demo``
has them); this script is its command line from a checkout::

    python datasets/haptic_tracker/make_haptic_tracker.py [--out DIR] [--seed N]

(default --out: the packaged folder), the same as ``python -m pipelines.samples.haptic_tracker``.
"""

import sys
from pathlib import Path

try:
    import pipelines  # noqa: F401
except ImportError:                       # a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipelines.samples.haptic_tracker import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
