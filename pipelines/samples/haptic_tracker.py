"""Make the haptic → tracker sample: 68 groups × 6 paired points with known ground truth.

A 3D Systems Touch stylus tip (source, haptic base frame) and the same tip seen by an
OptiTrack (destination, tracker frame). The haptic frame maps to the tracker frame by a known
affine map: a rotation and translation, per-axis encoder scale errors of about 1 % and a small
shear, as an uncalibrated Touch shows. Each group is six touches within a 30 mm cube around
a place in the Touch's 160 × 120 × 70 mm workspace. Noise: 0.06 mm per axis on the haptic
side, 0.05 mm per axis on the tracker side; five groups hold one user-picking outlier of
0.8–2.5 mm on the haptic side.

Writes, into --out (default: :data:`SAMPLE_DIR`, the copy shipped with the package as package
data): pairs.csv (metres) and ground_truth.yaml (the affine T_tracker_haptic as a transform YAML,
with the generator's parameters). Deterministic: the same seed gives the same files.
Command line: ``python -m pipelines.samples.haptic_tracker [--out DIR] [--seed N]``.
"""

import argparse
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..io import PointPairs, TransformRecord, write_point_pairs, write_transform_yaml

#: the shipped sample (package data of pipelines.samples)
SAMPLE_DIR = Path(__file__).resolve().parent / "data" / "haptic_tracker"

SEED = 20180611
N_GROUPS, PER_GROUP = 68, 6
WORKSPACE_MM = np.array([160.0, 120.0, 70.0])
GROUP_SIZE_MM = 30.0
SIGMA_HAPTIC_MM, SIGMA_TRACKER_MM = 0.06, 0.05
N_OUTLIER_GROUPS, OUTLIER_MM = 5, (0.8, 2.5)


def ground_truth_affine():
    """The true T_tracker_haptic (4×4, metres): R · diag(scales) · shear, plus translation."""
    R = Rotation.from_rotvec([0.35, -1.15, 0.42]).as_matrix()
    K = np.array([[1.012, 0.004, -0.002], [0.0, 0.991, 0.003], [0.0, 0.0, 1.006]])
    T = np.eye(4)
    T[:3, :3] = R @ K
    T[:3, 3] = [0.412, -0.153, 1.347]
    return T


def make(seed: int = SEED):
    """Return (PointPairs, T_true, outlier row indices)."""
    rng = np.random.default_rng(seed)
    T = ground_truth_affine()
    centres = (rng.uniform(-0.5, 0.5, (N_GROUPS, 3)) * (WORKSPACE_MM - GROUP_SIZE_MM)) * 1e-3
    offsets = rng.uniform(-0.5, 0.5, (N_GROUPS, PER_GROUP, 3)) * GROUP_SIZE_MM * 1e-3
    true_src = (centres[:, None, :] + offsets).reshape(-1, 3)
    true_dst = true_src @ T[:3, :3].T + T[:3, 3]
    src = true_src + rng.normal(0.0, SIGMA_HAPTIC_MM * 1e-3, true_src.shape)
    dst = true_dst + rng.normal(0.0, SIGMA_TRACKER_MM * 1e-3, true_dst.shape)
    groups = rng.choice(N_GROUPS, N_OUTLIER_GROUPS, replace=False)
    rows = np.sort(groups * PER_GROUP + rng.integers(0, PER_GROUP, N_OUTLIER_GROUPS))
    direction = rng.normal(size=(len(rows), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    src[rows] += direction * rng.uniform(*OUTLIER_MM, (len(rows), 1)) * 1e-3
    labels = np.repeat([f"g{i + 1:02d}" for i in range(N_GROUPS)], PER_GROUP)
    return PointPairs(src, dst, labels), T, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=SAMPLE_DIR)
    ap.add_argument("--seed", type=int, default=SEED)
    args = ap.parse_args(argv)
    pairs, T, rows = make(args.seed)
    write_point_pairs(args.out / "pairs.csv", pairs)
    write_transform_yaml(args.out / "ground_truth.yaml", TransformRecord(
        matrix=T, parent="tracker", child="haptic", method="ground truth", n_samples=len(pairs),
        transform_type="affine",
        extra={"generator": {"module": "pipelines.samples.haptic_tracker", "seed": args.seed,
                             "groups": N_GROUPS, "points_per_group": PER_GROUP,
                             "sigma_haptic_mm_per_axis": SIGMA_HAPTIC_MM,
                             "sigma_tracker_mm_per_axis": SIGMA_TRACKER_MM,
                             "outlier_rows": rows.tolist(), "outlier_groups": sorted({str(pairs.group[r]) for r in rows}),
                             "outlier_mm_range": list(OUTLIER_MM)}}))
    print(f"wrote {args.out / 'pairs.csv'} ({len(pairs)} points) and {args.out / 'ground_truth.yaml'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
