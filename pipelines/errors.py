"""Exceptions of the toolkit. Every error a user can cause derives from AmbfppError,
so the CLI reports it as one line instead of a traceback."""


class AmbfppError(ValueError):
    """Base class of errors caused by input (files, arguments, geometry)."""


class GeometryError(AmbfppError):
    """A rotation, quaternion or transform that is not what it claims to be."""


class FileFormatError(AmbfppError):
    """A file that does not follow its documented format; the message names the file and line."""

    def __init__(self, path, line, message):
        self.path, self.line = str(path), line
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")


class RegistrationError(AmbfppError):
    """Point sets that cannot be registered (too few, degenerate, NaN, mismatched)."""


class CalibrationError(AmbfppError):
    """Data that cannot calibrate what was asked (too few poses, too little rotation, degenerate motion)."""


class SyncError(AmbfppError):
    """Streams that cannot be aligned in time or paired (too short an overlap, no motion, no clear peak)."""


class AnalysisError(AmbfppError):
    """A recording that cannot give the measurement asked for (no stationary segments, too few steps)."""


class CameraError(AmbfppError):
    """Images, boards or views that cannot calibrate a camera (board never found, too few views,
    unreadable bag topic, inconsistent stereo pairs)."""


class PluginError(AmbfppError):
    """A plugin, replay or camera setting that cannot work (topics and files that do not pair up, no ROS
    master, a camera that AMBF cannot represent)."""


class RenderError(AmbfppError):
    """A scene or camera that cannot be rendered into labels (unknown backend, camera without a
    pinhole model, mesh without triangles, pose that is not a rigid transform)."""


class DatasetError(AmbfppError):
    """A training set that cannot be written, read or exported as asked (unknown compression, a
    partial file from another session, a missing camera, a damaged or foreign HDF5 file)."""


class VideoError(AmbfppError):
    """Video input that cannot be read or processed (unreadable frames, fields of different
    shapes, a bag without the image topic asked for)."""


class RefineError(AmbfppError):
    """Input that cannot be refined as asked (unknown object, no stereo rig for a stereo request,
    missing frames, a prior that is not a covariance)."""
