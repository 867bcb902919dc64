"""Label rendering: instance masks, depth, visible fractions, boxes, poses and keypoints for
each frame of a recorded session (:mod:`pipelines.session`), aligned to the real frames.

Two backends give the same labels: ``"pyrender"`` (OpenGL through OSMesa, the default;
``PYOPENGL_PLATFORM=osmesa`` is set, if unset, when the backend is first built, never at
``import pipelines``) and ``"raycast"`` (open3d ``RaycastingScene``, no OpenGL).

Cameras (:class:`pipelines.io.CameraModel`):

- raw frames (``rectified: false``): labels are in the distorted image. The scene is rendered
  with an undistorted pinhole camera (K's fx, fy, enlarged so that no pixel of the distorted
  image falls outside it) and warped to the distorted image by ``cv2.remap`` with
  nearest-neighbour sampling (masks and depth alike, so depth never mixes an object with the
  background or with another object). With zero distortion and zero skew nothing is warped.
- rectified frames (``rectified: true``): the image is the rectified one: points are rotated
  by the camera's R (``p_rect = R p_cam``) and projected with ``P[:, :3]``, no distortion.
  The fourth column of P (the stereo baseline) is not used: the session's T_cam_obj is
  already in this camera's own frame.

Pixel centres are at integer coordinates (OpenCV). A pixel belongs to an object when the
ray through its centre hits the object's mesh; depth is the camera-frame z of that hit.

Per frame and camera, :func:`render_session` yields ``(camera_key, frame_index, labels)`` with
``labels`` a :class:`FrameLabels` (N = number of session objects, in the session's id order;
M = number of keypoints over all objects, in object order then keypoint order; H×W the
camera's image size):

=================  ===================  ==========================================================
field              dtype, shape         meaning
=================  ===================  ==========================================================
camera             str                  camera key
frame              int                  frame index in the session camera (0-based)
time               float                frame time (s)
width, height      int                  image size W, H (px)
K                  float64 (3, 3)       intrinsics of the labelled image (raw: the camera K;
                                        rectified: P[:, :3])
dist               float64 (n,)         distortion of the labelled image (raw: the camera's
                                        coefficients; rectified: zeros(5))
objects            tuple of N str       object names
ids                uint16 (N,)          mask id of each object (from session.yaml)
mask               uint16 (H, W)        instance mask: object id, 0 = background
depth              float32 (H, W)       camera-frame z in metres, 0 where no object
present            bool (N,)            the object has a (finite) pose in this frame
T_cam_obj          float64 (N, 4, 4)    pose of the object in the labelled image's camera frame
                                        (raw: as in the session; rectified: [R|0] @ T_cam_obj),
                                        metres; NaN where absent
px_visib           int64 (N,)           pixels of the object in ``mask``
px_all             int64 (N,)           pixels of the object rendered alone (inside the image)
visib_fract        float64 (N,)         px_visib / px_all (BOP's visib_fract); 0 if px_all == 0
bbox_visib         int32 (N, 4)         x, y, w, h of the visible mask; −1s when px_visib == 0
bbox_obj           int32 (N, 4)         x, y, w, h of the object rendered alone, clipped to the
                                        image; −1s when px_all == 0
keypoint_names     tuple of M str       "object.keypoint", e.g. "drill.tip"
keypoint_object    int64 (M,)           index into ``objects`` of each keypoint's object
keypoints          float64 (M, 2)       pixel (u, v) by cv2.projectPoints with K and dist;
                                        NaN when the object is absent or the point is behind
                                        the camera
keypoint_depth     float64 (M,)         camera-frame z of the keypoint (m), NaN when absent
keypoint_visible   bool (M,)            inside the image and not hidden: the rendered depth at
                                        the nearest pixel is 0 or ≥ keypoint_depth − 2 mm
=================  ===================  ==========================================================

``render_session(session, camera_key=None, backend="pyrender", roi=True, progress=True)``:
``session`` is a :class:`pipelines.session.Session` or a path to ``session.yaml`` (or its
folder); ``camera_key`` None renders every camera in turn, else only that one; ``roi`` renders
only the pixel rectangle covering the present objects (same labels, faster); ``progress``
shows a tqdm bar on stderr. Frames are rendered in order; images are not read.

``session_labels(backend)`` is the labels source that :func:`pipelines.dataset.package_session`
takes (what ``ambfpp package --backend`` passes): the packager never imports the renderer.

Before anything is rendered or written, ``ambfpp render`` and ``ambfpp package`` check the
inputs the same way (:func:`check_inputs`: every frame image exists, is an 8-bit image of the
camera's size and not cut short, :mod:`.frames`; every mesh reads), so both refuse the same
session. The packager does it through the labels source's ``check`` method
(:meth:`SessionLabels.check`).

Modules: :mod:`.frames` (the frame-image check), :mod:`.labels` (FrameLabels, CameraPlan/camera_plan, LabelRenderer, render_session,
session_labels; the rendering method), :mod:`.backends` (pyrender / raycast), :mod:`.overlay` (draw_overlay,
write_overlays: contour previews on the real frames), :mod:`.export` (render_to_folder: the
files of ``ambfpp render`` and their layout). Importing this package needs only numpy (and
scipy through :mod:`pipelines.geometry`); OpenCV, open3d and pyrender load when used.
"""

from .export import render_to_folder  # noqa: F401
from .frames import check_frame_image, check_frame_images  # noqa: F401
from .labels import (CameraPlan, FrameLabels, LabelRenderer, SessionLabels, camera_plan, check_inputs,  # noqa: F401
                     load_session_meshes, render_session, session_labels)
from .overlay import draw_overlay, write_overlays  # noqa: F401
