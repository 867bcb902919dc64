"""Camera YAML (ROS camera_calibration), stereo YAML and their errors."""

import numpy as np
import pytest
import yaml
from hypothesis import given, strategies as st

from pipelines import geometry
from pipelines.errors import FileFormatError
from pipelines.io import CAMERA_YAML_KEYS, CameraModel, read_camera_yaml, write_camera_yaml

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@given(fx=st.floats(50, 5000), fy=st.floats(50, 5000), cx=st.floats(0, 2000), cy=st.floats(0, 2000),
       dist=st.lists(finite, min_size=8, max_size=8), rational=st.booleans(), rot=st.lists(finite, min_size=3, max_size=3))
def test_camera_yaml_round_trip_is_exact(tmp_path_factory, fx, fy, cx, cy, dist, rational, rot):
    model_name = "rational_polynomial" if rational else "plumb_bob"
    n = 8 if rational else 5
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    R = geometry.so3_exp(rot)
    P = np.hstack([K, [[-fx * 0.02], [0], [0]]])
    cam = CameraModel(K=K, dist=dist[:n], width=1920, height=1080, name="microscope_right",
                      distortion_model=model_name, R=R, P=P)
    p = write_camera_yaml(tmp_path_factory.mktemp("cam") / "right.yaml", cam)
    back = read_camera_yaml(p)
    assert np.array_equal(back.K, K) and np.array_equal(back.dist, np.asarray(dist[:n]))
    assert np.array_equal(back.R, R) and np.array_equal(back.P, P)
    assert (back.width, back.height, back.name, back.distortion_model) == (1920, 1080, "microscope_right", model_name)


def test_camera_yaml_has_the_ros_layout(tmp_path):
    """What camera_calibration_parsers reads: the eight keys in ROS's order, each matrix a
    {rows, cols, data} mapping with row-major data; mono defaults R = I, P = [K | 0]."""
    K = np.array([[536.07, 0, 342.37], [0, 536.02, 235.54], [0, 0, 1]])
    p = write_camera_yaml(tmp_path / "left.yaml", CameraModel(K=K, dist=[0.1, -0.2, 0.001, 0.002, 0.05],
                                                              width=640, height=480, name="left"))
    doc = yaml.safe_load(p.read_text())
    assert tuple(doc) == CAMERA_YAML_KEYS
    shapes = {"camera_matrix": (3, 3), "distortion_coefficients": (1, 5), "rectification_matrix": (3, 3),
              "projection_matrix": (3, 4)}
    for key, (rows, cols) in shapes.items():
        assert doc[key]["rows"] == rows and doc[key]["cols"] == cols and len(doc[key]["data"]) == rows * cols
    assert doc["camera_matrix"]["data"][2] == 342.37 and doc["distortion_model"] == "plumb_bob"
    assert np.array_equal(np.reshape(doc["rectification_matrix"]["data"], (3, 3)), np.eye(3))
    assert np.array_equal(np.reshape(doc["projection_matrix"]["data"], (3, 4)), np.hstack([K, np.zeros((3, 1))]))
    assert "data: [536.07, 0.0, 342.37" in p.read_text()      # flow lists, as ROS writes them


ROS_YAML = """image_width: 640
image_height: 480
camera_name: narrow_stereo/left
camera_matrix:
  rows: 3
  cols: 3
  data: [430.2, 0, 306.6, 0, 430.1, 240.3, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.36, 0.11, 0.002, -0.001, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [430.2, 0, 306.6, 0, 0, 430.1, 240.3, 0, 0, 0, 1, 0]
"""


def test_reads_a_file_written_by_ros(tmp_path):
    (tmp_path / "ros.yaml").write_text(ROS_YAML)
    cam = read_camera_yaml(tmp_path / "ros.yaml")
    assert cam.name == "narrow_stereo/left" and cam.image_size == (640, 480)
    assert cam.K[0, 0] == 430.2 and cam.dist.shape == (5,) and cam.P.shape == (3, 4)


@pytest.mark.parametrize("old, new, message", [
    ("image_width: 640\n", "", "missing key\\(s\\) image_width"),
    ("  cols: 5\n  data: [-0.36, 0.11, 0.002, -0.001, 0]", "  cols: 3\n  data: [-0.36, 0.11, 0.002]",
     "plumb_bob has 4, 5 or 8 coefficients, got 3"),
    ("distortion_model: plumb_bob", "distortion_model: equidistant", "equidistant \\(fisheye\\) distortion is not supported"),
    ("distortion_model: plumb_bob", "distortion_model: fisheye62", "distortion_model: expected one of"),
    ("  rows: 3\n  cols: 4\n  data: [430.2", "  rows: 3\n  cols: 3\n  data: [430.2", "projection_matrix: expected 3×4, got 3×3"),
    ("data: [1, 0, 0, 0, 1, 0, 0, 0, 1]", "data: [1, 0, 0, 0, 1, 0, 0, 0, -1]", "determinant is negative"),
    ("data: [430.2, 0, 306.6, 0, 430.1, 240.3, 0, 0, 1]", "data: [430.2, 0, 306.6, 0, 430.1, 240.3, 0, 0]",
     "rows × cols = 9 but data has 8"),
    ("data: [430.2, 0, 306.6, 0, 430.1, 240.3, 0, 0, 1]", "data: [-430.2, 0, 306.6, 0, 430.1, 240.3, 0, 0, 1]",
     "fx, fy > 0"),
    ("data: [-0.36, 0.11, 0.002, -0.001, 0]", "data: [1e300, 0.11, 0.002, -0.001, 0]",
     "bad.yaml:\\d+: distortion_coefficients: k1 = 1e\\+300 is absurd: expected \\|coefficient\\| ≤ 1e\\+06"),
    ("data: [-0.36, 0.11, 0.002, -0.001, 0]", "data: [-0.36, 0.11, 0.002, -0.001, -2e7]",
     "distortion_coefficients: k3 = -2e\\+07 is absurd"),
])
def test_camera_yaml_errors_name_the_key(tmp_path, old, new, message):
    assert old in ROS_YAML
    (tmp_path / "bad.yaml").write_text(ROS_YAML.replace(old, new, 1))
    with pytest.raises(FileFormatError, match=message):
        read_camera_yaml(tmp_path / "bad.yaml")


def test_large_but_real_distortion_coefficients_still_read(tmp_path):
    # narrow-field lenses fit k3 in the hundreds and rational denominators alike: they are not absurd
    (tmp_path / "ok.yaml").write_text(ROS_YAML.replace("data: [-0.36, 0.11, 0.002, -0.001, 0]",
                                                       "data: [-0.36, 0.11, 0.002, -0.001, 950.0]", 1))
    assert read_camera_yaml(tmp_path / "ok.yaml").dist[4] == 950.0


def test_write_refuses_a_model_that_would_not_read_back(tmp_path):
    with pytest.raises(FileFormatError, match="rational_polynomial has 8 coefficients, got 5"):
        write_camera_yaml(tmp_path / "x.yaml", CameraModel(K=np.eye(3), dist=np.zeros(5), width=4, height=4,
                                                           distortion_model="rational_polynomial"))
    assert not (tmp_path / "x.yaml").exists()
