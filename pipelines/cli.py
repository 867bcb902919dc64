"""``ambfpp``: the command line. Each subcommand parses its arguments, calls one public
library function and prints what it found; errors caused by input print one line and exit 2."""

import argparse
import sys
from pathlib import Path

from . import __version__
from .errors import AmbfppError


def _register_points(args):
    from .io import read_point_pairs, write_transform_yaml
    from .registration import register_points
    pairs = read_point_pairs(args.pairs)
    res = register_points(pairs.src, pairs.dst, args.method)
    path = write_transform_yaml(args.output, res.to_record(parent=args.parent, child=args.child))
    print(f"{args.method}: {res.n_points} points, FRE RMS {res.fre_rms * 1e3:.4f} mm, "
          f"max {res.distances.max() * 1e3:.4f} mm, condition {res.condition:.1f}")
    if res.decomposition is not None:
        d = res.decomposition
        print(f"  scales {' '.join(f'{s:.5f}' for s in d.scales)}, shear {' '.join(f'{s:+.5f}' for s in d.shear)}")
    print(f"wrote {path}")


def _register_evaluate(args):
    from .io import read_point_pairs
    from .registration import evaluate_groups
    from .report import write_group_report
    pairs = read_point_pairs(args.pairs)
    evals = [evaluate_groups(pairs, args.method, args.metric, cv=cv, min_group_points=args.min_group_points)
             for cv in ((False, True) if args.cv else (False,))]
    table = write_group_report(evals, args.out, source=args.pairs)
    print(f"{args.method}, {len(evals[0].groups)} groups, per-group {args.metric}:")
    print(table)
    print(f"report: {Path(args.out) / 'stats.md'}")


def _demo(args):
    from .demo import run_demo
    print(run_demo(args.out))


def build_parser():
    from .registration import METHODS, METRICS
    p = argparse.ArgumentParser(prog="ambfpp", description="AMBF++: calibration, registration and training data "
                                "for tracked surgical scenes and the AMBF simulator.")
    p.add_argument("--version", action="version", version=f"ambfpp {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    reg = sub.add_parser("register", help="point-set registration and its evaluation")
    rsub = reg.add_subparsers(dest="register_command", required=True, metavar="SUBCOMMAND")
    pts = rsub.add_parser("points", help="fit one transform dst ≈ T(src) to a paired-point CSV")
    pts.add_argument("pairs", help="CSV with src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]")
    pts.add_argument("--method", choices=list(METHODS), default="rigid")
    pts.add_argument("-o", "--output", required=True, help="transform YAML to write")
    pts.add_argument("--parent", default="dst", help="frame name of the destination points (default: dst)")
    pts.add_argument("--child", default="src", help="frame name of the source points (default: src)")
    pts.set_defaults(func=_register_points)

    ev = rsub.add_parser("evaluate", help="per-group error statistics, table and plots")
    ev.add_argument("pairs", help="CSV with a group column")
    ev.add_argument("--method", choices=list(METHODS), default="affine")
    ev.add_argument("--metric", choices=list(METRICS), default="rmse",
                    help="per-group figure: rmse (mm), mean distance (mm) or mse (mm²); default rmse")
    ev.add_argument("--cv", action="store_true", help="also leave-one-group-out cross-validation")
    ev.add_argument("--min-group-points", type=int, default=3, help="smallest group accepted (default: 3)")
    ev.add_argument("--out", required=True, help="folder for stats.md, stats.json, per_group.csv and plots")
    ev.set_defaults(func=_register_evaluate)

    demo = sub.add_parser("demo", help="run the sample evaluation and write a report")
    demo.add_argument("--out", default="out/demo", help="report folder (default: out/demo)")
    demo.set_defaults(func=_demo)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except AmbfppError as e:
        print(f"ambfpp: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"ambfpp: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
