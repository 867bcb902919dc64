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


# --------------------------------------------------------------------------- bad frame images and meshes
import shutil  # noqa: E402

from pipelines.errors import AmbfppError, FileFormatError  # noqa: E402
from pipelines.render import check_inputs, session_labels  # noqa: E402


def _break_missing(root):
    (root / "left" / "f001.png").unlink()
    return root / "left" / "f001.png", "no such frame image"


def _break_truncated(root):
    p = root / "left" / "f001.png"
    p.write_bytes(p.read_bytes()[:2000])
    return p, "cut short"


def _break_empty(root):
    p = root / "left" / "f001.png"
    p.write_bytes(b"")
    return p, "empty"


def _break_size(root):
    for p in sorted((root / "left").glob("*.png")):
        cv2.imwrite(str(p), np.zeros((240, 320, 3), np.uint8))
    return root / "left" / "f000.png", "image is 320×240, the camera model says 640×480"


def _break_not_an_image(root):
    csv = root / "left" / "frames.csv"
    text = csv.read_text().replace("f001.png", str(root / "notes.txt"))
    (root / "notes.txt").write_text("root:x:0:0:root:/root:/bin/bash\n")
    csv.write_text(text)
    return root / "notes.txt", "not a readable image"


def _break_16bit(root):
    p = root / "left" / "f001.png"
    cv2.imwrite(str(p), np.zeros((480, 640), np.uint16))
    return p, "expected an 8-bit image"


def _break_jpeg_truncated(root):
    csv = root / "left" / "frames.csv"
    img = cv2.imread(str(root / "left" / "f001.png"))
    ok, buf = cv2.imencode(".jpg", img)
    (root / "left" / "f001.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    csv.write_text(csv.read_text().replace("f001.png", "f001.jpg"))
    return root / "left" / "f001.jpg", "JPEG cut short"


def _break_middle(root):
    p = root / "left" / "f001.png"
    data = bytearray(p.read_bytes())
    data[200:4000] = bytes(3800)                      # header and IEND intact, the pixels damaged
    p.write_bytes(bytes(data))
    return p, "damaged: CRC mismatch"


BAD_FRAMES = {"damaged-middle": _break_middle, "missing": _break_missing, "truncated": _break_truncated, "empty": _break_empty, "size": _break_size,
              "not-an-image": _break_not_an_image, "16-bit": _break_16bit, "jpeg-truncated": _break_jpeg_truncated}


@pytest.fixture
def broken_toy(toy, tmp_path):
    def make(breaker):
        root = tmp_path / "toy"
        shutil.copytree(toy[0].parent, root)
        bad, expect = breaker(root)
        return root / "session.yaml", bad, expect
    return make


@pytest.mark.parametrize("case", sorted(BAD_FRAMES))
def test_render_and_package_refuse_the_same_bad_frame_images(broken_toy, tmp_path, case):
    from pipelines.dataset import package_session
    session, bad, expect = broken_toy(BAD_FRAMES[case])
    errors = []
    with pytest.raises(FileFormatError) as e:
        render_to_folder(session, tmp_path / "labels", backend="raycast", progress=False)
    errors.append(str(e.value))
    assert not (tmp_path / "labels").exists()
    with pytest.raises(AmbfppError) as e:
        package_session(session, tmp_path / "t.h5", labels=session_labels("raycast"), progress=False)
    errors.append(str(e.value))
    assert not (tmp_path / "t.h5").exists() and not (tmp_path / "t.h5.partial").exists()
    for msg in errors:
        assert msg.startswith(f"{bad}:") and expect in msg and "\n" not in msg
    assert errors[0] == errors[1]                  # one check, shared


def test_a_good_jpeg_session_passes_the_check(toy, tmp_path):
    root = tmp_path / "toy"
    shutil.copytree(toy[0].parent, root)
    csv = root / "left" / "frames.csv"
    for p in sorted((root / "left").glob("*.png")):
        cv2.imwrite(str(p.with_suffix(".jpg")), cv2.imread(str(p)))
    csv.write_text(csv.read_text().replace(".png", ".jpg"))
    meshes = check_inputs(read_session(root / "session.yaml"))
    assert len(meshes) == 2 and all(len(F) > 0 for _, F in meshes)


@pytest.mark.parametrize("content,expect", [(b"", "mesh file is empty"), (b"garbage " * 50, "no triangles read")])
def test_package_refuses_a_bad_mesh_before_the_partial_file(toy, tmp_path, content, expect):
    from pipelines.dataset import package_session
    root = tmp_path / "toy"
    shutil.copytree(toy[0].parent, root)
    (root / "meshes" / "drill.stl").write_bytes(content)
    seen = []

    def watching(session, key):                     # never called: the check comes first
        seen.append(key)
        return iter(())
    lab = session_labels("raycast")
    watching.check, watching.labels_source = lab.check, "raycast"
    with pytest.raises(FileFormatError, match=expect) as e:
        package_session(root / "session.yaml", tmp_path / "t.h5", labels=watching, progress=False)
    assert str(e.value).startswith(str(root / "meshes" / "drill.stl")) and not seen
    assert not list(tmp_path.glob("t.h5*"))
    with pytest.raises(FileFormatError, match=expect):
        render_to_folder(root / "session.yaml", tmp_path / "labels", backend="raycast", progress=False)
    assert not (tmp_path / "labels").exists()


def test_package_without_a_check_removes_its_partial_file_on_a_bad_image(toy, tmp_path):
    from pipelines.dataset import package_session
    from pipelines.render import render_session as rs
    root = tmp_path / "toy"
    shutil.copytree(toy[0].parent, root)
    p = root / "left" / "f002.png"
    data = bytearray(p.read_bytes())
    data[200:4000] = bytes(3800)                      # header and end marker intact, the pixels damaged
    p.write_bytes(bytes(data))

    def plain(session, key):                          # a labels source without check()
        return rs(session, key, backend="raycast", progress=False)
    with pytest.raises(AmbfppError, match="f002.png"):
        package_session(root / "session.yaml", tmp_path / "t.h5", labels=plain, progress=False, checkpoint_frames=1)
    assert not list(tmp_path.glob("t.h5*"))
