"""The command line as a user runs it: the installed ``ambfpp`` script in a subprocess."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipelines.io import read_point_pairs, read_transform_yaml
from pipelines.registration import evaluate_groups, register_affine

from conftest import REPO

AMBFPP = Path(sys.executable).parent / "ambfpp"
SAMPLE = REPO / "pipelines" / "samples" / "data" / "haptic_tracker" / "pairs.csv"


def run(*args, ok=True):
    p = subprocess.run([str(AMBFPP), *map(str, args)], capture_output=True, text=True, env={"MPLBACKEND": "Agg",
                       "PATH": "/usr/bin:/bin"})
    if ok:
        assert p.returncode == 0, p.stderr
    return p


def test_help_and_version():
    out = run("--help").stdout
    for cmd in ("register", "demo"):
        assert cmd in out
    assert "points" in run("register", "--help").stdout
    from pipelines import __version__
    assert run("--version").stdout.strip() == f"ambfpp {__version__}"


def test_register_points_writes_yaml_that_reads_back(tmp_path):
    p = run("register", "points", SAMPLE, "--method", "affine", "-o", tmp_path / "T.yaml",
            "--parent", "tracker", "--child", "haptic")
    assert "FRE RMS" in p.stdout and "scales" in p.stdout
    rec = read_transform_yaml(tmp_path / "T.yaml")
    pairs = read_point_pairs(SAMPLE)
    assert np.array_equal(rec.matrix, register_affine(pairs.src, pairs.dst).matrix)
    assert (rec.parent, rec.child, rec.transform_type, rec.n_samples) == ("tracker", "haptic", "affine", 408)


def test_register_evaluate_writes_report(tmp_path):
    out = tmp_path / "eval"
    p = run("register", "evaluate", SAMPLE, "--method", "affine", "--cv", "--metric", "rmse", "--out", out)
    assert "| median |" in p.stdout and str(out / "stats.md") in p.stdout
    for name in ("line.png", "box.png", "hist.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 5000
    doc = json.loads((out / "stats.json").read_text())
    ev = evaluate_groups(read_point_pairs(SAMPLE), "affine", "rmse", cv=True)
    assert doc["stats"]["cv"] == pytest.approx(ev.stats, rel=1e-12)
    rows = (out / "per_group.csv").read_text().splitlines()
    assert rows[0] == "group,n_points,fit_all_rmse_mm,cv_rmse_mm" and len(rows) == 69
    assert float(rows[5].split(",")[3]) == pytest.approx(ev.errors[4], rel=1e-12)
    assert "| variance (mm²) |" in (out / "stats.md").read_text()
    assert not [f for f in out.iterdir() if f.name.startswith(".")]          # no temporary files left


@pytest.mark.parametrize("text, where, message", [
    ("src_x,src_y,src_z,dst_x,dst_y\n1,2,3,4,5\n", ":1: ", "missing column(s) dst_z"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z\n1,2,3,4,5,6\n1,two,3,4,5,6\n", ":3: ", "src_y: expected a number"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z\n1,2,3,4,5,NaN\n", ":2: ", "expected a finite number"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z\n1,2,3,4,5,6,7\n", ":2: ", "expected 6 fields"),
])
def test_bad_files_give_one_line_errors(tmp_path, text, where, message):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    p = run("register", "points", bad, "-o", tmp_path / "T.yaml", ok=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.startswith(f"ambfpp: error: {bad}{where}") and message in p.stderr
    assert not (tmp_path / "T.yaml").exists()


def test_degenerate_points_and_missing_file(tmp_path):
    flat = tmp_path / "flat.csv"
    flat.write_text("src_x,src_y,src_z,dst_x,dst_y,dst_z\n" + "".join(
        f"{x},{y},0,{x},{y},1\n" for x, y in [(0, 0), (1, 0), (0, 1), (1, 1), (2, 3)]))
    p = run("register", "points", flat, "--method", "affine", "-o", tmp_path / "T.yaml", ok=False)
    assert p.returncode == 2 and "coplanar" in p.stderr and "Traceback" not in p.stderr
    p = run("register", "evaluate", tmp_path / "none.csv", "--out", tmp_path / "x", ok=False)
    assert p.returncode == 2 and "No such file" in p.stderr


def test_haptic_tracker_evaluation(tmp_path):
    from pipelines.samples.demo import haptic_tracker_evaluation
    text = haptic_tracker_evaluation(tmp_path)
    assert "| affine | 68 |" in text
    assert (tmp_path / "haptic_tracker" / "summary.md").read_text() == text
    assert (tmp_path / "haptic_tracker" / "affine" / "box.png").exists()


def test_pipelines_never_imports_rospy():
    code = ("import sys, pipelines.cli, pipelines.registration, pipelines.report, pipelines.samples.demo; "
            "sys.exit(int(any(m.split('.')[0] in ('rospy', 'genpy', 'roslib') for m in sys.modules)))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
