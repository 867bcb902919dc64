"""`ambfpp package` and `ambfpp dataset info|verify|export-bop` through the CLI entry point."""

import json

import h5py
import numpy as np

from pipelines.cli import main
from pipelines.dataset import FrameDataset

from session_support import make_toy_session


def test_package_info_verify_export(tmp_path, capsys):
    session, truth = make_toy_session(tmp_path / "s", n_frames=3)
    out = tmp_path / "train.h5"
    assert main(["package", str(session), "-o", str(out), "--backend", "raycast", "--no-progress"]) == 0
    assert "3 frames" in capsys.readouterr().out
    ds = FrameDataset(out, camera="left")
    assert len(ds) == 3
    assert np.allclose(ds[0]["objects"]["drill"]["T_cam_obj"], truth["T_cam_drill"][0])
    ds.close()
    assert main(["dataset", "info", str(out)]) == 0
    assert "drill (id 1)" in capsys.readouterr().out
    assert main(["dataset", "verify", str(out)]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["dataset", "export-bop", str(out), "--out", str(tmp_path / "bop")]) == 0
    capsys.readouterr()
    gt = json.loads(next((tmp_path / "bop").rglob("scene_gt.json")).read_text())
    assert {e["obj_id"] for e in gt["0"]} == {1, 2}
    with h5py.File(out, "r+") as f:                  # wrong content: an undeclared mask id
        f["cameras/left/mask"][1, 10, 10] = 9
    assert main(["dataset", "verify", str(out)]) == 2
    assert "mask" in capsys.readouterr().out


def test_render_cli(tmp_path, capsys):
    session, _ = make_toy_session(tmp_path / "s", n_frames=2)
    assert main(["render", str(session), "--out", str(tmp_path / "labels"), "--backend", "raycast",
                 "--overlays", "1"]) == 0
    assert "rendered 2 frames" in capsys.readouterr().out
    doc = json.loads((tmp_path / "labels" / "left" / "labels.json").read_text())
    assert len(list((tmp_path / "labels" / "left" / "mask").glob("*.png"))) == 2 and doc
