"""The session inputs that labels are made for, checked before anything is rendered or written:
the frame images (each exists, is a file, is an 8-bit PNG or JPEG — or another image OpenCV
reads — of the camera's size and not cut short: :func:`pipelines.io.image.check_frame_image`).
``ambfpp render`` and ``ambfpp package`` (through :meth:`SessionLabels.check`) run the same
check, so they refuse the same inputs.
"""

import os

from ..io.image import check_frame_image


def check_frame_images(session, camera_keys=None):
    """Check every frame image of the session's cameras (``camera_keys``, None for all) with
    :func:`check_frame_image` against the camera's image size; the first bad one raises
    FileFormatError naming it. PNG and JPEG files are not decoded."""
    keys = list(session.cameras) if camera_keys is None else list(camera_keys)
    for key in keys:
        cam = session.cameras[key]
        for path in cam.files:
            check_frame_image(os.fspath(path), cam.model.width, cam.model.height)
