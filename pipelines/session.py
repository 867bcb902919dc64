"""A recorded session, as the label renderer and the packager read it: cameras with their
frames, the objects with their meshes, and each object's pose in each camera per frame.

The file format (``session.yaml``), its reader and its writer live in
:mod:`pipelines.io.session_yaml`; this module keeps the names the renderer, the packager and
users import::

    from pipelines.session import read_session
    s = read_session("session/")          # or the session.yaml itself
    s.cameras["left"].poses["drill"]      # (F, 4, 4) T_cam_obj, NaN where absent

See :mod:`pipelines.io.session_yaml` for the layout, the rules (camera keys and object names are
plain names; ids unique; poses matched to frames within :data:`TIME_TOLERANCE_S`) and the errors.
"""

from .io.session_yaml import (SESSION_SPEC, TIME_TOLERANCE_S, Session, SessionCamera, SessionObject, read_session,
                              read_session_yaml, write_session_yaml)

__all__ = ["SESSION_SPEC", "TIME_TOLERANCE_S", "Session", "SessionCamera", "SessionObject", "read_session",
           "read_session_yaml", "write_session_yaml"]
