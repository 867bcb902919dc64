import csv

import cv2
import numpy as np
import pytest

from pipelines.camera.board import Board
from pipelines.camera.detect import detect_chessboard
from pipelines.cli import main
from pipelines.video.deinterlace import (VideoError, comb_ratio, deinterlace, deinterlace_video, detect_interlacing,
                                         split_fields)
from pipelines.samples.synthetic_video import moving_board_sequence, weave_fields

BOARD = Board("chessboard", 9, 6, 0.012)
K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)


@pytest.fixture(scope="module")
def interlaced():
    return moving_board_sequence(BOARD, K, SIZE, n_frames=6, speed_m_s=0.5, seed=1)


@pytest.fixture(scope="module")
def progressive():
    return moving_board_sequence(BOARD, K, SIZE, n_frames=6, speed_m_s=0.5, seed=2, interlaced=False)


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0 ** 2 / mse)


def test_detection_is_right_on_every_frame(interlaced, progressive):
    rep_i = detect_interlacing(interlaced.frames)
    rep_p = detect_interlacing(progressive.frames)
    assert rep_i.interlaced.all() and rep_i.overall, rep_i.ratios
    assert not rep_p.interlaced.any() and not rep_p.overall, rep_p.ratios
    # a margin on both sides of the threshold
    assert rep_i.ratios.min() > 2 * rep_p.ratios.max()


def test_deinterlaced_frames_are_closer_to_the_truth(interlaced):
    for raw, top, bottom in zip(interlaced.frames, interlaced.truth_first, interlaced.truth_second):
        kept_top = deinterlace(raw, "top")
        kept_bottom = deinterlace(raw, "bottom")
        assert psnr(kept_top, top) > psnr(raw, top) + 3
        assert psnr(kept_bottom, bottom) > psnr(raw, bottom) + 3
        assert kept_top.dtype == raw.dtype and kept_top.shape == raw.shape
        assert np.array_equal(kept_top[::2], raw[::2]) and np.array_equal(kept_bottom[1::2], raw[1::2])


def test_corners_found_after_deinterlacing_not_before(interlaced):
    raw_found = [detect_chessboard(f, BOARD) is not None for f in interlaced.frames]
    fixed = [detect_chessboard(deinterlace(f, "top"), BOARD) for f in interlaced.frames]
    assert not any(raw_found)
    assert all(c is not None for c in fixed)
    # and the corners sit where the board was at the top field's time (within a pixel)
    from pipelines.camera.synthetic import SyntheticCamera, project_corners
    cam = SyntheticCamera(K, None, SIZE)
    for c, P in zip(fixed, interlaced.T_cam_board):
        assert np.median(np.linalg.norm(c - project_corners(BOARD, cam, P[0]), axis=1)) < 1.0


def test_line_interpolation_exact_on_linear_ramps():
    ramp = np.tile(np.arange(10.0)[:, None] * 3.0, (1, 4))
    for keep in ("top", "bottom"):
        out = deinterlace(ramp, keep)
        assert np.allclose(out[1:-1], ramp[1:-1])      # interior lines rebuilt exactly
    colour = np.stack([ramp, ramp * 2, ramp + 1], axis=2).astype(np.uint8)
    assert deinterlace(colour, "bottom").shape == colour.shape
    with pytest.raises(VideoError, match="keep must be"):
        deinterlace(ramp, "middle")


def test_split_fields_times_and_content(interlaced):
    raw = interlaced.frames[2]
    (t0, a), (t1, b) = split_fields(raw, 1.0, 1 / 30)
    assert t0 == 1.0 and np.isclose(t1, 1.0 + 1 / 60)
    assert np.array_equal(a, deinterlace(raw, "top")) and np.array_equal(b, deinterlace(raw, "bottom"))
    (u0, c), _ = split_fields(raw, 1.0, 1 / 30, top_first=False)
    assert np.array_equal(c, deinterlace(raw, "bottom"))


def test_weave_and_comb_basics():
    flat = np.full((32, 32), 100, np.uint8)
    assert comb_ratio(flat) == 0.0
    with pytest.raises(VideoError, match="differ in shape"):
        weave_fields(flat, flat[:16])


def test_folder_video_and_cli(interlaced, tmp_path, capsys):
    src = tmp_path / "frames"
    src.mkdir()
    for i, f in enumerate(interlaced.frames):
        cv2.imwrite(str(src / f"f{i:03d}.png"), f)
    (src / "f999.png").write_bytes(b"not an image")
    warnings = []
    run = deinterlace_video(src, tmp_path / "out", split=True, fps=30, progress=False, warn=warnings.append)
    assert run.report.overall and len(run.written) == 2 * len(interlaced.frames)
    assert any("f999.png" in w for w in warnings)
    rows = list(csv.DictReader(open(tmp_path / "out" / "frames.csv")))
    assert [r["field"] for r in rows[:2]] == ["top", "bottom"]
    # a folder has no clock: the first frame is at one frame period (never 0, the TUM "hidden" stamp)
    assert [float(r["frame_time"]) for r in rows[:3]] == pytest.approx([1 / 30, 1 / 30 + 1 / 60, 2 / 30], abs=1e-12)
    first = cv2.imread(str(tmp_path / "out" / rows[0]["file"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(first, deinterlace(interlaced.frames[0], "top"))
    # a video file OpenCV can read (lossless FFV1 is not always there: MJPG is)
    vid = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 30, SIZE, isColor=False)
    for f in interlaced.frames:
        w.write(f)
    w.release()
    assert main(["video", "deinterlace", str(vid), "--detect-only", "--start-time", "2", "--out",
                 str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    assert "interlaced" in out and f"{len(interlaced.frames)} frames" in out
    rows = list(csv.DictReader(open(tmp_path / "v" / "interlace.csv")))
    assert len(rows) == len(interlaced.frames) and all(r["interlaced"] == "1" for r in rows)
    assert [float(r["time"]) for r in rows] == pytest.approx(2 + np.arange(len(rows)) / 30, abs=1e-9)
    assert main(["video", "deinterlace", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2


def test_bag_topic_source(interlaced, tmp_path):
    from test_bag import IMG, raw_image, write_bag
    t0 = 1700000000.0
    msgs = [("/microscope/left/image_raw", IMG, raw_image(t0 + i / 30, f, "mono8"))
            for i, f in enumerate(interlaced.frames)]
    write_bag(tmp_path / "rec.bag", msgs)
    run = deinterlace_video(tmp_path / "rec.bag", tmp_path / "out", topic="/microscope/left/image_raw",
                            progress=False)
    assert run.report.overall and run.report.interlaced.all()
    assert [w[1] for w in run.written] == pytest.approx(t0 + np.arange(len(interlaced.frames)) / 30, abs=1e-6)
    first = cv2.imread(str(run.written[0][0]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(first, deinterlace(interlaced.frames[0], "top"))
    with pytest.raises(VideoError, match="needs --topic"):
        list(deinterlace_video(tmp_path / "rec.bag", tmp_path / "o2", progress=False).written)


@pytest.mark.parametrize("odd", ["smaller", "gray"])
def test_a_folder_of_mixed_image_sizes_is_refused_naming_the_image_and_leaves_nothing(tmp_path, capsys, odd):
    rng = np.random.default_rng(3)
    src = tmp_path / "vid"
    src.mkdir()
    for i in range(4):
        img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        if i == 2:
            img = img[:24, :32] if odd == "smaller" else img[:, :, 0]
        cv2.imwrite(str(src / f"{i:03d}.png"), img)
    out = tmp_path / "out"
    with pytest.raises(VideoError) as e:
        deinterlace_video(src, out, progress=False)
    want = "32×24 px, 3 channels" if odd == "smaller" else "64×48 px, 1 channel"
    assert str(e.value).startswith(f"{src / '002.png'}: frame 2 is {want}, but the first frame ({src / '000.png'}) is "
                                   "64×48 px, 3 channels"), str(e.value)
    assert not out.exists()                      # the two frames written before the odd one are gone too
    assert main(["video", "deinterlace", str(src), "--out", str(out)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and "002.png" in err[0]
    assert not out.exists()
