import numpy as np
import pytest

from pipelines.errors import FileFormatError
from pipelines.session import read_session

from session_support import make_toy_session


def test_read_toy_session(tmp_path):
    path, truth = make_toy_session(tmp_path)
    s = read_session(path)
    assert list(s.objects) == ["drill", "phantom"] and s.objects["drill"].scale == 1e-3
    cam = s.cameras["left"]
    assert len(cam) == 5 and np.allclose(cam.times, truth["times"])
    assert np.allclose(cam.poses["drill"][:4], truth["T_cam_drill"][:4]) and np.isnan(cam.poses["drill"][4]).all()
    assert np.allclose(cam.poses["phantom"], truth["T_cam_phantom"])
    assert s.objects["drill"].keypoints["tip"][2] == pytest.approx(0.115)
    assert read_session(tmp_path).hash == s.hash and len(s.hash) == 64


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["objects"]["phantom"].update(id=1), "objects.phantom.id: expected a unique integer"),
    (lambda d: d["objects"]["drill"].update(mesh="nope.stl"), "objects.drill.mesh: no such file 'nope.stl'"),
    (lambda d: d["objects"]["drill"].update(colour="red"), "objects.drill.colour: unknown key (expected one of mesh, units, id, keypoints)"),
    (lambda d: d["poses"]["left"].update(probe="x.tum"), "poses.left.probe: unknown object (expected one of drill, phantom)"),
    (lambda d: d.pop("cameras"), "missing key 'cameras'"),
    (lambda d: d.update(cameras={}), "cameras: expected a non-empty mapping"),
    (lambda d: d["cameras"].update({"../up": d["cameras"]["left"]}), "cameras.../up: expected a plain camera key"),
    (lambda d: d["objects"].update({"/abs/drill": d["objects"]["drill"]}), "objects./abs/drill: expected a plain object"),
    (lambda d: d["objects"]["drill"].update(keypoints=[0, 0, 1]), "objects.drill.keypoints: expected a mapping"),
    (lambda d: d["objects"]["drill"].update(keypoints={"tip": [0, 0, 1e300]}), "objects.drill.keypoints.tip: |value|"),
    (lambda d: d["objects"]["drill"].update(id=True), "objects.drill.id: expected an integer"),
    (lambda d: d["cameras"]["left"].update(frames="."), "cameras.left.frames: '.' is a directory"),
    (lambda d: d["objects"]["drill"].update(units="inch"), "objects.drill.units: expected one of"),
])
def test_session_errors_name_the_key(tmp_path, edit, message):
    import yaml
    path, _ = make_toy_session(tmp_path, n_frames=2)
    doc = yaml.safe_load(path.read_text())
    edit(doc)
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(FileFormatError) as e:
        read_session(path)
    assert str(e.value).startswith(str(path)) and message in str(e.value)
