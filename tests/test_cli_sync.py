"""`ambfpp sync estimate|pair` and `ambfpp analyze tracker-accuracy` through the CLI entry point."""

import numpy as np
import pytest

from pipelines.cli import main
from pipelines.io import read_tum, write_tum

from test_sync import _write_tracker_tum, simulate
from test_tracker_accuracy import stage_recording


def test_sync_estimate_and_pair(tmp_path, capsys):
    ta, Ta, tb, Tb, _ = simulate(7, -0.034, duration=30.0)
    _write_tracker_tum(tmp_path / "tracker.tum", ta, Ta)
    write_tum(tmp_path / "video.tum", tb, Tb)
    assert main(["sync", "estimate", str(tmp_path / "tracker.tum"), str(tmp_path / "video.tum"),
                 "--plot", str(tmp_path / "offset.png")]) == 0
    out = capsys.readouterr().out
    offset_ms = float(out.split("time offset ")[1].split(" ms")[0])
    assert abs(offset_ms + 34.0) < 1.0 and (tmp_path / "offset.png").stat().st_size > 0
    (tmp_path / "frames.csv").write_text("frame_time\n" + "".join(f"{float(t)!r}\n" for t in tb))
    assert main(["sync", "pair", str(tmp_path / "tracker.tum"), str(tmp_path / "frames.csv"), "--offset-s",
                 str(offset_ms / 1e3), "-o", str(tmp_path / "paired.tum"), "--index", str(tmp_path / "idx.csv")]) == 0
    assert "frames paired" in capsys.readouterr().out
    assert len(read_tum(tmp_path / "paired.tum")) > 0.9 * len(tb)


def test_sync_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "a.tum").write_text("0.0 0 0 0 0 0 0 1\n0.01 0 0 0 0 0 0 1\n")
    assert main(["sync", "estimate", str(tmp_path / "a.tum"), str(tmp_path / "a.tum")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ambfpp: error: ") and len(err.strip().splitlines()) == 1


def test_tracker_accuracy_cli(tmp_path, capsys):
    times, T, steps, _ = stage_recording(5)
    ok = times != 0                      # the recorder left hidden samples out of the file
    write_tum(tmp_path / "stage.tum", times[ok], T[ok])
    assert main(["analyze", "tracker-accuracy", str(tmp_path / "stage.tum"), "--step-mm", "5",
                 "--out", str(tmp_path / "acc")]) == 0
    out = capsys.readouterr().out
    assert "measured step" in out and (tmp_path / "acc" / "tracker_accuracy.png").is_file()
    mean = float(out.split("measured step ")[1].split(" ")[0])
    assert mean == pytest.approx(np.mean(steps), abs=0.01)


def test_sync_estimate_with_an_output_that_is_a_directory_writes_no_plot(tmp_path, capsys):
    ta, Ta, tb, Tb, _ = simulate(7, -0.034, duration=30.0)
    _write_tracker_tum(tmp_path / "tracker.tum", ta, Ta)
    write_tum(tmp_path / "video.tum", tb, Tb)
    (tmp_path / "out").mkdir()
    assert main(["sync", "estimate", str(tmp_path / "tracker.tum"), str(tmp_path / "video.tum"), "-o",
                 str(tmp_path / "out"), "--plot", str(tmp_path / "offset.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'out'}: cannot write: is a directory" in err[0], err
    assert not (tmp_path / "offset.png").exists() and not any((tmp_path / "out").iterdir())
    # the other way round: the plot path is the directory, and no YAML is left either
    assert main(["sync", "estimate", str(tmp_path / "tracker.tum"), str(tmp_path / "video.tum"), "-o",
                 str(tmp_path / "offset.yaml"), "--plot", str(tmp_path / "out")]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert not (tmp_path / "offset.yaml").exists()


def test_sync_pair_refuses_a_repeated_frame_time(tmp_path, capsys):
    ta, Ta, tb, Tb, _ = simulate(7, -0.034, duration=30.0)
    _write_tracker_tum(tmp_path / "tracker.tum", ta, Ta)
    times = [float(t) for t in tb[:10]]
    times[4] = times[3]
    (tmp_path / "frames.csv").write_text("frame_time\n" + "".join(f"{t!r}\n" for t in times))
    assert main(["sync", "pair", str(tmp_path / "tracker.tum"), str(tmp_path / "frames.csv"), "--offset-s", "0",
                 "-o", str(tmp_path / "paired.tum"), "--index", str(tmp_path / "idx.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'frames.csv'}:6: frame_time {times[3]!r} repeats the time" in err[0], err
    assert not (tmp_path / "paired.tum").exists() and not (tmp_path / "idx.csv").exists()
