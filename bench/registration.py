#!/usr/bin/env python3
"""Fit time of each point-registration method, as a ratio against scipy's
``Rotation.align_vectors`` on the same points, measured in the same run.

Prints a Markdown table: N, then per method the median time (µs) and the ratio to
align_vectors (lower is faster). align_vectors solves rotation only (Kabsch, on centred
points here), so a ratio near 1 means the rest of the fit (validation, translation,
residuals, degeneracy checks) costs little.
"""

import argparse
import platform
import timeit

import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.registration import METHODS, register_points


def median_time(fn, repeat, number):
    return float(np.median(timeit.repeat(fn, repeat=repeat, number=number))) / number


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 100, 10_000])
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec([0.3, -0.5, 0.8])
    print(f"# point registration fit time (python {platform.python_version()}, numpy {np.__version__}, "
          f"median of {args.repeat} repeats)\n")
    head = "| N | align_vectors (µs) | " + " | ".join(f"{m} (µs, ×)" for m in METHODS) + " |"
    print(head)
    print("|---:|---:|" + "---:|" * len(METHODS))
    for n in args.sizes:
        a = rng.uniform(-0.1, 0.1, (n, 3))
        b = R.apply(a) + [0.1, 0.2, 0.3] + rng.normal(0, 1e-4, (n, 3))
        number = max(1, 20_000 // n)

        def baseline():
            Rotation.align_vectors(b - b.mean(0), a - a.mean(0))
        base = median_time(baseline, args.repeat, number)
        cells = []
        for m in METHODS:
            t = median_time(lambda: register_points(a, b, m), args.repeat, number)
            cells.append(f"{t * 1e6:.0f} ({t / base:.2f}×)")
        print(f"| {n} | {base * 1e6:.0f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
