#!/usr/bin/env python3
"""Point registration: fit time of every method against scipy, and the four closed-form rigid
methods compared on Lorusso, Eggert & Fisher's axes.

Prints Markdown:

1. fit time of each method in ``METHODS``, median µs and the ratio to scipy's
   ``Rotation.align_vectors`` on the same points in the same run (align_vectors solves rotation
   only, Kabsch on centred points here, so a ratio near 1 means the rest of the fit costs little);
2. (a) accuracy against isotropic Gaussian noise σ on N points spread over a 100 mm cube: median
   rotation error (°) and translation error (mm) over the trials, each method's ratio to the SVD
   method's, and the largest difference from the SVD's rotation in any trial;
3. (b) degenerate sets, noise-free: coplanar, near-collinear (perpendicular spread a fraction of
   the length), exactly 3 points, 3 collinear points, a 1 mm cube 100 m from the origin: per
   method the largest rotation error, or how often it raised and the message;
4. (c) fit time against N from 3 to 10⁶: median µs and the ratio to the SVD method.

Methods take turns inside every repeat, so a load change hits all alike. Reference: Lorusso,
Eggert and Fisher, "A comparison of four algorithms for estimating 3-D rigid transformations",
BMVC 1995.
"""

import argparse
import os
import platform
import re
import time

import numpy as np
from scipy.spatial.transform import Rotation

from pipelines import geometry
from pipelines.errors import RegistrationError
from pipelines.registration import METHODS, register_points

#: the four closed-form rigid methods of Lorusso et al., the SVD one first (the reference)
FOUR = ("rigid", "horn", "orthonormal", "dual-quaternion")
LABEL = {"rigid": "SVD (rigid)", "horn": "unit quaternion (horn)", "orthonormal": "orthonormal matrices",
         "dual-quaternion": "dual quaternion"}


def interleaved_times(fns, repeat, number):
    """Median seconds per call of each function, the functions taking turns within every repeat."""
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            times[k].append((time.perf_counter() - t0) / number)
    return {k: float(np.median(v)) for k, v in times.items()}


def random_pose(rng):
    return geometry.make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.5, 0.5, 3))


def errors(res, T):
    """Rotation error (°) and translation error (mm) of a fit against the true T."""
    return (np.degrees(geometry.rotation_angle(res.matrix[:3, :3].T @ T[:3, :3])),
            1e3 * float(np.linalg.norm(res.matrix[:3, 3] - T[:3, 3])))


def fit_time_table(sizes, repeat, rng):
    R = Rotation.from_rotvec([0.3, -0.5, 0.8])
    print(f"### Fit time against scipy (median of {repeat} repeats)\n")
    print("| N | align_vectors (µs) | " + " | ".join(f"{m} (µs, ×)" for m in METHODS) + " |")
    print("|---:|---:|" + "---:|" * len(METHODS))
    for n in sizes:
        a = rng.uniform(-0.1, 0.1, (n, 3))
        b = R.apply(a) + [0.1, 0.2, 0.3] + rng.normal(0, 1e-4, (n, 3))
        fns = {"align_vectors": lambda: Rotation.align_vectors(b - b.mean(0), a - a.mean(0))}
        fns.update({m: (lambda m=m: register_points(a, b, m)) for m in METHODS})
        t = interleaved_times(fns, repeat, max(1, 2000 // n))
        base = t.pop("align_vectors")
        print(f"| {n} | {base * 1e6:.0f} | " + " | ".join(f"{t[m] * 1e6:.0f} ({t[m] / base:.2f}×)" for m in METHODS)
              + " |")
    print()


def noise_table(sizes, sigmas_mm, trials, rng):
    print(f"### (a) Error against isotropic noise ({trials} trials per row; points uniform in a 100 mm cube, "
          "random pose)\n")
    print("Median rotation error (°) / translation error (mm); in brackets the ratio of both medians to the SVD "
          "method's (its largest distance from 1); last column the largest rotation difference from the SVD fit in "
          "any trial.\n")
    print("| N | σ (mm) | " + " | ".join(LABEL[m] for m in FOUR) + " | max Δ vs SVD (rad) |")
    print("|---:|---:|" + "---|" * len(FOUR) + "---:|")
    for n in sizes:
        for sigma in sigmas_mm:
            err = {m: [] for m in FOUR}
            worst = 0.0
            for _ in range(trials):
                a = rng.uniform(0.0, 0.1, (n, 3))
                T = random_pose(rng)
                b = geometry.transform_points(T, a) + rng.normal(0, sigma * 1e-3, (n, 3))
                fits = {m: register_points(a, b, m) for m in FOUR}
                for m, res in fits.items():
                    err[m].append(errors(res, T))
                    worst = max(worst, geometry.rotation_angle(res.matrix[:3, :3].T @ fits["rigid"].matrix[:3, :3]))
            med = {m: np.median(np.array(v), axis=0) for m, v in err.items()}
            cells = [f"{med[m][0]:.5f} / {med[m][1]:.5f}" + ("" if m == "rigid" else _ratio(med[m] / med["rigid"]))
                     for m in FOUR]
            print(f"| {n} | {sigma:g} | " + " | ".join(cells) + f" | {worst:.1e} |")
    print()


def _ratio(r):
    """The ratios (rotation, translation) of medians to the SVD method's, as '(× 1 ± d)'."""
    d = float(np.abs(np.asarray(r) - 1).max())
    return " (× 1 exactly)" if d == 0 else f" (× 1 ± {d:.0e})"


def degenerate_sets(rng):
    """(name, source points) of the degenerate cases, noise-free; each call draws a new set."""
    length = 0.1

    def line(fraction):
        s = np.linspace(-length / 2, length / 2, 10)
        perp = rng.normal(0, fraction * length, (10, 2))
        return (np.outer(s, [0.6, 0.8, 0.0]) + perp[:, :1] * [0.8, -0.6, 0.0] + perp[:, 1:] * [0.0, 0.0, 1.0]
                + [0.05, 0.02, 0.1])
    plane = Rotation.random(random_state=rng).as_matrix()
    return [
        ("coplanar, 10 points", np.c_[rng.uniform(-0.05, 0.05, (10, 2)), np.zeros(10)] @ plane.T + 0.1),
        ("near-collinear, spread 1e-3 of length", line(1e-3)),
        ("near-collinear, spread 1e-6 of length", line(1e-6)),
        ("near-collinear, spread 1e-9 of length", line(1e-9)),
        ("exactly 3 points", rng.uniform(-0.05, 0.05, (3, 3))),
        ("3 collinear points", np.outer([0.0, 0.03, 0.1], [0.6, 0.8, 0.0]) + 0.1),
        ("1 mm cube 100 m from the origin", rng.uniform(-5e-4, 5e-4, (10, 3)) + 100.0),
    ]


def degenerate_table(trials, rng):
    print(f"### (b) Degenerate sets (noise-free, {trials} draws per row)\n")
    print("Largest rotation error against the truth over the draws, or how many draws raised "
          "RegistrationError (message below).\n")
    print("| set | " + " | ".join(LABEL[m] for m in FOUR) + " |")
    print("|---|" + "---|" * len(FOUR))
    messages = []
    rows = {}
    for _ in range(trials):
        for name, a in degenerate_sets(rng):
            T = random_pose(rng)
            b = geometry.transform_points(T, a)
            row = rows.setdefault(name, {m: ([], []) for m in FOUR})
            for m in FOUR:
                try:
                    row[m][0].append(geometry.rotation_angle(register_points(a, b, m).matrix[:3, :3].T @ T[:3, :3]))
                except RegistrationError as e:
                    # the message names condition numbers, which vary from draw to draw: keep the first of a kind
                    kind = re.sub(r"~?\d[\d.e+-]*( rad)?|any angle", "#", str(e))
                    known = [i for i, (k, _) in enumerate(messages) if k == (m, kind)]
                    if not known:
                        messages.append(((m, kind), str(e)))
                        known = [len(messages) - 1]
                    row[m][1].append(known[0] + 1)
    for name, row in rows.items():
        cells = []
        for m in FOUR:
            errs, raised = row[m]
            parts = []
            if raised:
                refs = ",".join(f"[{i}]" for i in sorted(set(raised)))
                parts.append(f"raised {len(raised)}/{trials} {refs}")
            if errs:
                parts.append(f"{max(errs):.1e} rad")
            cells.append("; ".join(parts))
        print(f"| {name} | " + " | ".join(cells) + " |")
    print()
    for i, (_, text) in enumerate(messages, 1):
        print(f"[{i}] {text}  ")
    print()


def time_table(sizes, rng):
    print("### (c) Fit time against N (median µs; in brackets the ratio to the SVD method)\n")
    print("| N | " + " | ".join(LABEL[m] for m in FOUR) + " |")
    print("|---:|" + "---:|" * len(FOUR))
    for n in sizes:
        a = rng.uniform(0.0, 0.1, (n, 3))
        b = geometry.transform_points(random_pose(rng), a) + rng.normal(0, 1e-4, (n, 3))
        t = interleaved_times({m: (lambda m=m: register_points(a, b, m)) for m in FOUR},
                              repeat=5 if n >= 100_000 else 9, number=max(1, 2000 // n))
        print(f"| {n} | " + " | ".join(f"{t[m] * 1e6:.0f} ({t[m] / t['rigid']:.2f}×)" for m in FOUR) + " |")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 100, 10_000], help="N of the scipy table")
    ap.add_argument("--repeat", type=int, default=15, help="repeats of the scipy table")
    ap.add_argument("--trials", type=int, default=200, help="noise trials per row of table (a)")
    ap.add_argument("--time-sizes", type=int, nargs="+", default=[3, 10, 100, 1000, 10_000, 100_000, 1_000_000])
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"# Point registration (python {platform.python_version()}, numpy {np.__version__}, "
          f"{os.cpu_count()} cores, load average {load})\n")
    fit_time_table(args.sizes, args.repeat, rng)
    noise_table([10, 100], [0.01, 0.1, 1.0], args.trials, rng)
    degenerate_table(20, rng)
    time_table(args.time_sizes, rng)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"_{time.perf_counter() - t0:.0f} s; load average at the end {load}_")


if __name__ == "__main__":
    main()
