"""The toolkit's file formats: every file a user brings or takes is read and written here, one
module per format, each with a symmetric reader and writer (README, "File formats").

=====================  ===================================================================
module                 format
=====================  ===================================================================
:mod:`.tum`            TUM pose files ``t tx ty tz qx qy qz qw``; the stamp-0 ("not visible") rule
:mod:`.points`         paired-point CSV ``src_x,…,dst_z[,group]`` and points CSV ``x,y,z``
:mod:`.transform_yaml` transform YAML (``parent``, ``child``, ``matrix``, residuals, covariance)
:mod:`.chain_yaml`     chain YAML: transforms with their uncertainties, composed left to right
:mod:`.camera_yaml`    ROS camera_calibration YAML (plumb_bob, rational_polynomial)
:mod:`.stereo_yaml`    stereo calibration YAML (also readable by ``cv2.FileStorage``)
:mod:`.frames`         frames CSV ``file,frame_time`` and frame-time CSVs
:mod:`.session_yaml`   session.yaml (read and write)
:mod:`.mesh`           triangle meshes (STL, PLY, OBJ, OFF) through open3d
:mod:`.cloud`          point clouds: PLY (ascii/binary), PCD (ascii/binary), NPY (N×3, N×4 with confidence)
:mod:`.image`          image files (PNG, JPEG, … as OpenCV decodes them) read as 8-bit gray or BGR, and
                       checked (size, depth, not cut short) without decoding
:mod:`.bag`            ROS 1 bags and ROS 2 bag folders through rosbags' AnyReader
:mod:`.spec`           the YAML loader and the declarative checker every YAML reader uses
:mod:`.base`           atomic writes, text reading, number and name checks shared by all
=====================  ===================================================================

Every reader refuses what is wrong with one :class:`pipelines.errors.FileFormatError` naming
the file, the line or key, and what was expected: missing files and directories, binary or
non-UTF-8 files, deeply nested YAML, non-finite or physically absurd numbers (|coordinate| >
1e4 m), stamps out of order where order matters, and names that would become paths. Every
writer goes through :func:`atomic_write` (temporary file + rename, the umask honoured, a full
disk one error and no file). Heavy libraries (PyYAML, open3d, rosbags, OpenCV) are imported
only by the functions that need them.
"""

from .base import (MAX_ABS_COORDINATE_M, PLAIN_NAME, UNIT_SCALE, atomic_write, check_coordinates, check_name,
                   content_lines, is_plain_name, npy_bytes, parse_float, plain, read_bytes, read_lines, read_text)
from .cloud import CLOUD_SUFFIXES, PointCloudData, read_cloud, write_cloud
from .chain_yaml import CHAIN_SPEC, ChainFile, ChainLinkRecord, read_chain_yaml, write_chain_yaml
from .camera_yaml import (CAMERA_YAML_KEYS, DISTORTION_MODELS, REFUSED_MODELS, CameraModel, check_camera_model,
                          read_camera_yaml, write_camera_yaml)
from .frames import FRAMES_COLUMNS, FrameTimes, read_frame_times, read_frames_csv, write_frames_csv
from .points import (PAIR_COLUMNS, POINT_COLUMNS, PointPairs, read_length_table, read_point_pairs, read_points,
                     read_points_frame, write_point_pairs, write_points)
from .session_yaml import (SESSION_SPEC, TIME_TOLERANCE_S, Session, SessionCamera, SessionObject, read_session,
                           read_session_doc, read_session_yaml, write_session_yaml)
from .spec import MAX_DEPTH, SpecError, load_yaml, read_spec, read_yaml_mapping
from .stereo_yaml import STEREO_YAML_MATRICES, read_stereo_yaml, write_stereo_yaml
from .transform_yaml import TRANSFORM_TYPES, TransformRecord, read_transform_yaml, write_transform_yaml, yaml_matrix
from .tum import (HIDDEN_STAMP, TUM_COLUMNS, PoseTrajectory, check_stamps, poses_at_times, read_tum, visible_mask,
                  write_tum)

# names of the former single-module pipelines.io, kept for the callers that use them
_read_lines = read_lines
_parse_float = parse_float
_read_length_table = read_length_table
_plain = plain
_yaml_matrix = yaml_matrix
_check_camera_model = check_camera_model

__all__ = [
    "MAX_ABS_COORDINATE_M", "PLAIN_NAME", "UNIT_SCALE", "atomic_write", "check_coordinates", "check_name",
    "content_lines", "is_plain_name", "parse_float", "plain", "read_bytes", "read_lines", "read_text",
    "CLOUD_SUFFIXES", "PointCloudData", "read_cloud", "write_cloud",
    "CHAIN_SPEC", "ChainFile", "ChainLinkRecord", "read_chain_yaml", "write_chain_yaml",
    "CAMERA_YAML_KEYS", "DISTORTION_MODELS", "REFUSED_MODELS", "CameraModel", "check_camera_model",
    "read_camera_yaml", "write_camera_yaml",
    "FRAMES_COLUMNS", "FrameTimes", "read_frame_times", "read_frames_csv", "write_frames_csv",
    "PAIR_COLUMNS", "POINT_COLUMNS", "PointPairs", "read_length_table", "read_point_pairs", "read_points", "read_points_frame",
    "write_point_pairs", "write_points",
    "SESSION_SPEC", "TIME_TOLERANCE_S", "Session", "SessionCamera", "SessionObject", "read_session",
    "read_session_doc", "read_session_yaml", "write_session_yaml",
    "MAX_DEPTH", "SpecError", "load_yaml", "read_spec", "read_yaml_mapping",
    "STEREO_YAML_MATRICES", "read_stereo_yaml", "write_stereo_yaml",
    "TRANSFORM_TYPES", "TransformRecord", "read_transform_yaml", "write_transform_yaml", "yaml_matrix",
    "HIDDEN_STAMP", "TUM_COLUMNS", "PoseTrajectory", "check_stamps", "poses_at_times", "read_tum", "visible_mask",
    "write_tum",
]
