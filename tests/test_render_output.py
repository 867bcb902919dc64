"""Label renderer on a whole session: the FrameLabels layout the packager relies on, the label
files of ``ambfpp render`` read back, and the overlay previews."""

import json

import cv2
import numpy as np
import pytest

from pipelines.errors import RenderError
from pipelines.render import FrameLabels, render_session
from pipelines.render.export import render_to_folder
from pipelines.render.overlay import draw_overlay, object_color, write_overlays
from pipelines.session import read_session

from session_support import make_toy_session

N_FRAMES = 4


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    path, truth = make_toy_session(tmp_path_factory.mktemp("toy"), n_frames=N_FRAMES)
    return path, truth


@pytest.fixture(scope="module")
def labels(toy):
    return list(render_session(toy[0], progress=False))


def test_frame_labels_layout(toy, labels):
    session = read_session(toy[0])
    W, H = session.cameras["left"].model.image_size
    assert [(k, i) for k, i, _ in labels] == [("left", i) for i in range(N_FRAMES)]
    for key, i, lab in labels:
        assert isinstance(lab, FrameLabels) and lab.camera == "left" and lab.frame == i
        assert lab.time == pytest.approx(toy[1]["times"][i])
        assert (lab.width, lab.height) == (W, H) and lab.objects == ("drill", "phantom")
        assert lab.ids.dtype == np.uint16 and lab.ids.tolist() == [1, 2]
        assert lab.mask.dtype == np.uint16 and lab.mask.shape == (H, W)
        assert lab.depth.dtype == np.float32 and lab.depth.shape == (H, W)
        assert np.array_equal(lab.depth > 0, lab.mask > 0)
        assert set(np.unique(lab.mask)) <= {0, 1, 2}
        assert lab.present.dtype == bool and lab.present.shape == (2,)
        assert lab.T_cam_obj.shape == (2, 4, 4) and lab.T_cam_obj.dtype == np.float64
        for f in ("px_visib", "px_all"):
            assert getattr(lab, f).dtype == np.int64 and getattr(lab, f).shape == (2,)
        assert lab.visib_fract.dtype == np.float64 and np.all((0 <= lab.visib_fract) & (lab.visib_fract <= 1))
        for f in ("bbox_visib", "bbox_obj"):
            assert getattr(lab, f).dtype == np.int32 and getattr(lab, f).shape == (2, 4)
        assert lab.keypoint_names == ("drill.tip",) and lab.keypoint_object.tolist() == [0]
        assert lab.keypoints.shape == (1, 2) and lab.keypoint_depth.shape == (1,) and lab.keypoint_visible.dtype == bool
        model = session.cameras["left"].model
        assert np.allclose(lab.K, model.K) and np.allclose(lab.dist, model.dist)
        for k, oid in enumerate(lab.ids):
            assert lab.px_visib[k] == np.count_nonzero(lab.mask == oid) <= lab.px_all[k]
    # the drill is not tracked in the last frame
    last = labels[-1][2]
    assert not last.present[0] and last.present[1] and last.px_visib[0] == 0 and np.isnan(last.keypoints[0]).all()
    assert np.allclose(labels[0][2].T_cam_obj[0], toy[1]["T_cam_drill"][0])


def test_render_session_errors(toy):
    with pytest.raises(RenderError, match="no camera 'right'"):
        next(render_session(toy[0], camera_key="right", progress=False))
    with pytest.raises(RenderError, match="unknown render backend"):
        next(render_session(toy[0], backend="optix", progress=False))


def test_render_to_folder_files_read_back(toy, labels, tmp_path):
    out = tmp_path / "labels"
    summary = render_to_folder(toy[0], out, backend="raycast", overlays=2, progress=False)
    doc = json.loads((out / "left" / "labels.json").read_text())
    assert doc["format"] == "ambfpp-labels-1" and doc["camera"] == "left" and doc["backend"] == "raycast"
    assert doc["image_size"] == [640, 480] and [o["name"] for o in doc["objects"]] == ["drill", "phantom"]
    assert len(doc["frames"]) == N_FRAMES
    for (_, i, lab), rec in zip(labels, doc["frames"]):
        mask = cv2.imread(str(out / "left" / rec["mask"]), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(out / "left" / rec["depth"]), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint16 and depth.dtype == np.float32 and depth.shape == (480, 640)
        # the raycast files agree with the pyrender labels up to edge pixels
        assert np.count_nonzero(mask != lab.mask) <= 0.01 * np.count_nonzero(lab.mask)
        same = (mask == lab.mask) & (mask > 0)
        assert np.median(np.abs(depth[same] - lab.depth[same])) < 1e-4
        assert rec["frame"] == i and rec["image"] == f"left/f{i:03d}.png"
        for k, o in enumerate(rec["objects"]):
            assert o["present"] == bool(lab.present[k]) and o["px_visib"] == np.count_nonzero(mask == o["id"])
            if o["present"]:
                assert np.allclose(o["T_cam_obj"], lab.T_cam_obj[k])
            else:
                assert o["T_cam_obj"] is None and o["bbox_visib"] == [-1, -1, -1, -1]
    assert doc["frames"][-1]["keypoints"][0] == {"name": "drill.tip", "uv": None, "z": None, "visible": False}
    assert sorted(p.name for p in (out / "left" / "overlay").iterdir()) == ["000000.png", "000002.png"]
    c = summary.cameras["left"]
    assert c.n_frames == N_FRAMES and c.visible_frames["phantom"] == N_FRAMES and c.n_overlays == 2
    assert summary.lines()[0].startswith(f"rendered {N_FRAMES} frames (1 camera(s), backend raycast)")


def test_overlay_draws_each_contour_in_its_colour(toy, labels):
    session = read_session(toy[0])
    lab = labels[1][2]
    image = cv2.imread(str(session.cameras["left"].files[1]))
    ov = draw_overlay(image, lab)
    assert ov.shape == image.shape and ov.dtype == np.uint8
    for k, oid in enumerate(lab.ids):
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        inner = cv2.erode((lab.mask == oid).astype(np.uint8), cross, borderValue=0)
        edge = (lab.mask == oid) & (inner == 0)            # a 4-neighbour outside: the contour
        other = cv2.dilate(((lab.mask > 0) & (lab.mask != oid)).astype(np.uint8), np.ones((3, 3), np.uint8))
        edge &= other == 0                                 # not where another outline may overdraw
        edge[:40] = False                                  # the legend text
        hit = np.all(ov[edge] == object_color(k), axis=1)
        assert edge.sum() > 100 and hit.mean() > 0.98, hit.mean()
    changed = np.any(ov != image, axis=2)
    grown = cv2.dilate((lab.mask > 0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    changed[:60] = False                                   # legend and keypoint circles
    assert np.all(~changed | grown)
    with pytest.raises(RenderError, match="image is 320×240 px"):
        draw_overlay(np.zeros((240, 320, 3), np.uint8), lab)


def test_write_overlays_png_and_video(toy, tmp_path):
    paths = write_overlays(toy[0], tmp_path, every=3, video=True, progress=False)
    assert [p.name for p in paths] == ["000000.png", "000003.png"] and all(p.is_file() for p in paths)
    cap = cv2.VideoCapture(str(tmp_path / "left.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 2
    with pytest.raises(RenderError, match="every: expected a positive integer"):
        write_overlays(toy[0], tmp_path, every=0)
