"""Benchmark of ``ambfpp refine`` (issue 17): time per 640×480 stereo frame pair and the error it
removes from 0.3 mm / 0.2° chain noise, on the sample session's drilling frames (true cameras,
true poses + noise; :func:`pipelines.samples.refine_demo.truth_stereo_session`).

    .venv/bin/python bench/refine.py [--frames 30] [--seed 17]

Prints a Markdown table. Times: ``refine_pose`` per stereo pair (its three renders of both views
included), and in the same run one LabelRenderer render of the same stereo pair (both views, a
new pose each time so nothing is reused), and their ratio.
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=17)
    args = ap.parse_args(argv)
    from pipelines import geometry
    from pipelines.refine.refine_files import accuracy_vs_truth, add_chain_noise, refine_session
    from pipelines.render.labels import LabelRenderer, cached_camera_plan
    from pipelines.samples import rig_session
    from pipelines.samples.refine_demo import median_stats, truth_stereo_session
    from pipelines.session import read_session
    from pipelines.samples.rig.scene import DRILL_TIP_MM
    tip = DRILL_TIP_MM * 1e-3                          # the bur centre in the drill's mesh frame, m
    sample = rig_session.ensure_sample_session()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = truth_stereo_session(sample, tmp / "session", args.frames)
        truth = {c: sample / "ground_truth" / f"drilling_{c}_drill.tum" for c in ("left", "right")}
        noisy = add_chain_noise(path, tmp / "noisy", "drill", 0.3, 0.2, seed=args.seed)
        t0 = time.perf_counter()
        res = refine_session(noisy, tmp / "refined", objects=["drill"], progress=False)
        wall = time.perf_counter() - t0
        before = median_stats(accuracy_vs_truth(noisy, "drill", truth, point=tip))
        after = median_stats(accuracy_vs_truth(res.session_yaml, "drill", truth, point=tip))
        # one label render of the same stereo pairs, in the same process
        s = read_session(noisy)
        names = list(s.objects)
        plans = {c: cached_camera_plan(s.cameras[c].model).result() for c in ("left", "right")}
        rng = np.random.default_rng(0)
        render_s = []
        with LabelRenderer.from_session(s) as r:
            for i in range(len(s.cameras["left"])):
                d = np.r_[rng.normal(0, 1e-5, 3), 0, 0, 0]           # a new pose: no reuse of the last render
                t1 = time.perf_counter()
                for c in ("left", "right"):
                    P = np.stack([s.cameras[c].poses[n][i] for n in names])
                    P[0] = geometry.perturb(P[0], d)
                    r.render(plans[c], P, c, i)
                render_s.append(time.perf_counter() - t1)
    per = np.array(res.frame_seconds)
    rend = float(np.median(render_s))
    c = res.counts("drill")
    print(f"## ambfpp refine: {len(per)} stereo pairs (640×480), drill, prior 0.3 mm / 0.2°, noise seed {args.seed}\n")
    print("| quantity | unrefined (chain + noise) | refined | refined / unrefined |")
    print("|---|---|---|---|")
    for key, label, unit, f in (("translation_mm", "translation error (median, both cameras)", "mm", ".3f"),
                                ("rotation_deg", "rotation error (median)", "°", ".3f"),
                                ("rotation_perp_deg", "rotation error without the drill's axis (median)", "°", ".3f"),
                                ("point_mm", "drill tip (bur centre) error (median)", "mm", ".3f")):
        print(f"| {label} | {before[key]:{f}} {unit} | {after[key]:{f}} {unit} | {100 * after[key] / before[key]:.0f} % |")
    print(f"| mask IoU vs true masks (median) | {before['iou']:.4f} | {after['iou']:.4f} | |")
    print(f"| frames refined / kept | | {c['refined']} / {c['kept']} | |")
    print(f"| time per stereo pair (median / p90) | | {1e3 * np.median(per):.0f} / {1e3 * np.percentile(per, 90):.0f} ms | |")
    print(f"| one label render of the stereo pair (median) | | {1e3 * rend:.1f} ms | ratio {np.median(per) / rend:.1f} |")
    print(f"| whole `refine_session` (read, refine, IoU, write) | | {wall:.1f} s, {1e3 * wall / max(len(per), 1):.0f} ms/pair | |")


if __name__ == "__main__":
    main()
