"""The command line starts light: importing it, building its parser and running a pivot calibration
pull in none of the heavy optional stacks (checked in a fresh interpreter; no timing here, see
bench/startup.py for the figures)."""

import json
import subprocess
import sys

import numpy as np

from pipelines import geometry
from pipelines.io import write_tum

HEAVY = ("cv2", "open3d", "pyrender", "h5py", "matplotlib", "scipy.optimize", "rospy")


def loaded(code):
    """Run ``code`` in a fresh interpreter; return which of HEAVY (and scipy.stats, yaml) it imported."""
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps([m for m in {HEAVY + ('scipy.stats', 'yaml')!r} if m in sys.modules]))")
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stderr
    return set(json.loads(p.stdout.strip().splitlines()[-1]))


def test_importing_the_cli_and_building_its_parser_stays_light():
    mods = loaded("import pipelines.cli as c\np = c.build_parser()\nassert 'calibrate' in p.format_help()")
    assert not mods & set(HEAVY), mods & set(HEAVY)


def test_help_stays_light():
    mods = loaded("import pipelines.cli as c\ntry:\n    c.main(['--help'])\nexcept SystemExit as e:\n"
                  "    assert e.code == 0")
    assert not mods & set(HEAVY), mods & set(HEAVY)


def test_a_pivot_calibration_run_stays_light(tmp_path):
    rng = np.random.default_rng(0)
    R = geometry.so3_exp(rng.normal(0, 0.3, (40, 3)))
    t = np.array([0.1, 0.2, 1.5]) - R @ np.array([0.0, 0.01, 0.15]) + rng.normal(0, 1e-4, (40, 3))
    write_tum(tmp_path / "pivot.tum", 1.0 + np.arange(40) * 0.01, geometry.make_transform(R, t))
    out = tmp_path / "tip.yaml"
    mods = loaded(f"import pipelines.cli as c\nassert c.main(['calibrate', 'pivot', {str(tmp_path / 'pivot.tum')!r}, "
                  f"'-o', {str(out)!r}]) == 0")
    assert out.is_file()
    assert not mods & (set(HEAVY) | {"scipy.stats"}), mods
    assert "yaml" in mods                                   # it did write the YAML record
