#!/usr/bin/env python3
"""Make the synthetic rig session (datasets/sample_session.md describes it).

The generator lives in the package, :mod:`pipelines.samples.rig_session` (so that an installed
``ambfpp demo`` has it); this script is its command line from a checkout::

    python datasets/make_sample_session.py --out DIR [--seed N] [--quick] [--no-progress]

which is the same as ``python -m pipelines.samples.rig_session ...``.
"""

import sys
from pathlib import Path

try:
    import pipelines  # noqa: F401
except ImportError:                       # a checkout without the package installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.samples.rig_session import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
