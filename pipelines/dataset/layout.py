"""AMBF++ training set: HDF5 layout, schema "ambfpp.training_set", version 1.

One HDF5 file, or a master file of virtual datasets (HDF5 VDS) over shard files
``<stem>-00000.h5``, ``<stem>-00001.h5``, ... in the same folder, each shard holding the
same layout for a block of frames. Open the master and it reads as one file; every shard
also reads on its own. This text is stored in the root attribute ``layout`` of every file.

Root attributes::

    schema           "ambfpp.training_set"          schema_version  1
    creator          "ambfpp"                       creator_version pipelines.__version__
    created_utc      ISO 8601 time of writing
    session_name     session.yaml ``name``          session_hash    Session.hash (sha256 of the
                                                    session YAML, calibrations, meshes, frame
                                                    lists and poses; not the images)
    labels_source    what made the labels ("pyrender", "raycast", or a function name)
    units            JSON {"length": "m", "time": "s", "depth": "m", "pixel": "px", "angle": "rad"}
    conventions      JSON: T_cam_obj meaning, OpenCV camera axes, quaternion order xyzw,
                     pixel centres at integer coordinates, RGB channel order, depth and mask
                     meaning, bbox form, what "absent" looks like (the CONVENTIONS dict below)
    objects          JSON {object name: mask id}, ids 1…65535, 0 is background
    cameras          JSON [camera keys]
    compression      JSON {"name", "filter", "options", "shuffle", "fletcher32", "requires"}
    requires_hdf5plugin  bool: readers must ``import hdf5plugin`` (blosc-lz4, zstd)
    complete         bool: True once every frame is written (a ``.partial`` file says False)
    shard_frames     frames per shard, 0 for a single file;  shards  JSON [shard file names]
                     (master only); in a shard: shard_index, shard_count
    part             "" for every frame of the session's cameras, else JSON {"cameras": [keys],
                     "frames": [first, end]} (end null: to the last frame): the file holds those
                     rows only (``package_part``; each camera's ``first_frame`` and ``n_frames``
                     say where they sit), and ``cameras`` lists the part's cameras
    rectification    "" for frames stored as recorded, else JSON {"source" (stereo YAML name),
                     "left_camera", "right_camera", "R1", "P1", "R2", "P2", "images", "labels"}:
                     ``package --rectify``: the frames were rectified when packaged
                     (cv2.initUndistortRectifyMap + cv2.remap, bilinear, black outside the
                     recorded frame) and the labels rendered for the rectified cameras
    layout           this text

``/cameras/<key>/`` (one group per session camera; N = that camera's frame count).
Attributes: ``K`` (3, 3) and ``distortion`` (n,) of the stored images (rectified frames:
``P[:, :3]`` and zeros), ``distortion_model``, ``P`` (3, 4), ``R`` (3, 3) as in the camera
YAML (rectified by the packager: R1/P1 or R2/P2 of the stereo YAML), ``image_size`` [W, H],
``rectified`` (the stored frames are rectified: recorded so, or by the packager, see the root
attribute ``rectification``; T_cam_obj is then in the rectified camera's frame, [R|0] T_cam_obj),
``n_frames`` N, ``first_frame`` (index of row 0 in the camera's full frame list: 0 except in a
shard or a part), ``frames_done`` (rows written).

=================  =====================  ==================================================
dataset            dtype, shape           meaning
=================  =====================  ==================================================
rgb                uint8 (N, H, W, 3)     the frame, channel order R, G, B (not OpenCV BGR)
depth              float32 (N, H, W)      camera-frame z of the surface (m), 0 = no surface
mask               uint16 (N, H, W)       object mask id per pixel, 0 = background
time               float64 (N,)           frame time (s)
source_index       int64 (N,)             index of the frame in the session camera's list
=================  =====================  ==================================================

``/cameras/<key>/objects/<name>/`` (one group per object, in id order). Attributes: ``id``
(mask id), ``keypoint_names`` (JSON list, K names), ``keypoints_obj_m`` (K, 3) in the
mesh frame (m), ``mesh_file`` (file name in the session), ``mesh_scale`` (to metres).

=================  =====================  ==================================================
present            bool (N,)              the object has a pose in this frame
T_cam_obj          float64 (N, 4, 4)      p_cam = T_cam_obj @ p_obj (m); NaN when absent
quaternion_xyzw    float64 (N, 4)         rotation of T_cam_obj, [x, y, z, w], w >= 0; NaN
translation_m      float64 (N, 3)         translation of T_cam_obj (m); NaN when absent
visib_fract        float32 (N,)           px_count_visib / px_count_all (BOP); 0 if unseen
px_count_visib     int32 (N,)             pixels of the object in ``mask``
px_count_all       int32 (N,)             pixels of the object rendered alone, in the image
bbox               int32 (N, 4)           x, y, w, h of the visible mask; -1s when none
bbox_obj           int32 (N, 4)           x, y, w, h of the object alone (clipped); -1s
keypoints_px       float32 (N, K, 2)      u, v in pixels; NaN when absent or behind camera
keypoints_visible  bool (N, K)            inside the image and not hidden
=================  =====================  ==================================================

``/stereo/`` (only when the session has a stereo calibration): ``T_right_left`` (4, 4),
``R`` (3, 3), ``T`` (3,) (p_right = R p_left + T, m), ``baseline_m`` (scalar); attributes
``left_camera``, ``right_camera``. In a file rectified by the packager they relate the rectified
cameras: R = R2 R R1ᵀ (identity up to rounding), T = R2 T.

Storage: rgb, depth and mask are chunked one frame per chunk; the other per-frame datasets
in blocks of up to 256 frames, uncompressed. Every per-frame dataset carries the Fletcher-32
checksum filter, so a damaged chunk fails to read instead of returning wrong values.
Compression of the image datasets: ``gzip`` (level 1, byte shuffle for depth and mask;
the default, readable by any HDF5 reader: h5py and numpy are all a trainer needs), ``lzf``
(h5py's, with shuffle; only h5py reads it), ``blosc-lz4``
(blosc's own shuffle) and ``zstd`` (level 3, with shuffle) through ``hdf5plugin``
(readers need ``import hdf5plugin``; :mod:`pipelines.dataset.loader` does it when the file
says so), ``none``. Why gzip level 1 is the default: the default must stay readable without
hdf5plugin, which rules out blosc and zstd, and lzf is h5py's alone; deflate at level 1 is
written by ISA-L's encoder (python-isal, a dependency of the writing side; zlib's when it is
missing), an order of magnitude faster than zlib's level 1 at the same size on 640×480 frames
(``bench/dataset.py`` part (e)), and it is still a standard zlib stream that every HDF5 reader
inflates. The packager compresses gzip chunks in threads and stores them with
``write_direct_chunk``; they read back as HDF5's own gzip chunks do.
"""

import json

SCHEMA = "ambfpp.training_set"
SCHEMA_VERSION = 1

UNITS = {"length": "m", "time": "s", "depth": "m", "pixel": "px", "angle": "rad"}

CONVENTIONS = {
    "T_cam_obj": "4x4 float64, p_cam = T_cam_obj @ p_obj: the pose of the object (mesh frame) in the camera "
                 "frame of the stored image, metres",
    "camera_axes": "OpenCV: x right, y down, z forward (optical axis)",
    "pixel_centres": "integer coordinates (OpenCV): pixel (u, v) covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]",
    "quaternion_order": "xyzw (Hamilton), w >= 0",
    "rgb_channel_order": "RGB",
    "depth": "camera-frame z of the surface in metres (not the ray length); 0 = no surface",
    "mask": "object mask id per pixel (root attribute objects), 0 = background",
    "bbox": "x, y, width, height in pixels, (x, y) the top-left pixel; -1 x 4 when there is none",
    "absent": "present = False: T_cam_obj, quaternion_xyzw, translation_m, keypoints_px are NaN, "
              "visib_fract 0, bboxes -1",
}

#: the compression names package_session accepts: filter, whether readers need hdf5plugin
COMPRESSIONS = {
    "gzip": {"filter": "gzip", "options": {"level": 1}, "shuffle": True, "requires": []},
    "lzf": {"filter": "lzf", "options": {}, "shuffle": True, "requires": []},
    "blosc-lz4": {"filter": "blosc", "options": {"cname": "lz4", "clevel": 5, "shuffle": "byte"},
                  "shuffle": False, "requires": ["hdf5plugin"]},
    "zstd": {"filter": "zstd", "options": {"clevel": 3}, "shuffle": True, "requires": ["hdf5plugin"]},
    "none": {"filter": None, "options": {}, "shuffle": False, "requires": []},
}
DEFAULT_COMPRESSION = "gzip"

#: per-frame datasets of a camera: name -> (dtype, shape after N, fill value, units, meaning);
#: "H", "W" and "K" (keypoint count) are filled in per camera / object
IMAGE_DATASETS = ("rgb", "depth", "mask")
FRAME_DATASETS = {
    "rgb": ("uint8", ("H", "W", 3), 0, "", "frame, channel order R, G, B"),
    "depth": ("float32", ("H", "W"), 0.0, "m", "camera-frame z of the surface, 0 = no surface"),
    "mask": ("uint16", ("H", "W"), 0, "", "object mask id per pixel, 0 = background"),
    "time": ("float64", (), float("nan"), "s", "frame time"),
    "source_index": ("int64", (), -1, "", "index of the frame in the session camera's frame list"),
}
OBJECT_DATASETS = {
    "present": ("bool", (), False, "", "the object has a pose in this frame"),
    "T_cam_obj": ("float64", (4, 4), float("nan"), "m", "p_cam = T_cam_obj @ p_obj; NaN when absent"),
    "quaternion_xyzw": ("float64", (4,), float("nan"), "", "rotation of T_cam_obj, x y z w, w >= 0"),
    "translation_m": ("float64", (3,), float("nan"), "m", "translation of T_cam_obj"),
    "visib_fract": ("float32", (), 0.0, "", "px_count_visib / px_count_all, 0 when unseen"),
    "px_count_visib": ("int32", (), 0, "px", "pixels of the object in mask"),
    "px_count_all": ("int32", (), 0, "px", "pixels of the object rendered alone, inside the image"),
    "bbox": ("int32", (4,), -1, "px", "x, y, w, h of the visible mask; -1 when none"),
    "bbox_obj": ("int32", (4,), -1, "px", "x, y, w, h of the object rendered alone, clipped; -1 when none"),
    "keypoints_px": ("float32", ("K", 2), float("nan"), "px", "u, v of each keypoint; NaN when absent or behind"),
    "keypoints_visible": ("bool", ("K",), False, "", "keypoint inside the image and not hidden"),
}
#: rows per chunk of the small per-frame datasets
SMALL_CHUNK_FRAMES = 256


def dataset_shape(tail, height=0, width=0, n_keypoints=0):
    """The per-frame shape of a dataset: ``tail`` of FRAME_DATASETS / OBJECT_DATASETS with
    H, W and K filled in."""
    sub = {"H": height, "W": width, "K": n_keypoints}
    return tuple(sub.get(d, d) if isinstance(d, str) else d for d in tail)


def root_attrs_json(attrs, key):
    """A JSON root attribute (units, conventions, objects, cameras, compression, shards) decoded."""
    value = attrs[key]
    if isinstance(value, bytes):
        value = value.decode()
    return json.loads(value)
