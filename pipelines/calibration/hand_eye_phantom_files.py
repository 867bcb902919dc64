"""``ambfpp calibrate hand-eye-from-phantom``: the point-cloud route to the microscope's X from
files (:mod:`pipelines.calibration.hand_eye_phantom`).

In: the rig marker's TUM (a still microscope, averaged), T_cam_phantom (the transform YAML of
``register surface``), and the phantom's pose in the tracker, either as a transform YAML
(``register phantom`` on tracker-frame points) or as the phantom marker's TUM (still, averaged)
plus T_phantommarker_phantom (``register phantom`` on points digitised with ``--reference``);
optionally a hand-eye X YAML to compare with. Out: X's transform YAML with its covariance.
Every transform YAML must be rigid and carry a covariance.
"""

from dataclasses import dataclass, field

from ..errors import CalibrationError
from ..io import read_transform_yaml, read_tum, write_transform_yaml
from .hand_eye_phantom import (STATIC_MAX_ROTATION_RAD, STATIC_MAX_TRANSLATION_M, HandEyeFromPhantom, StaticPose,
                               hand_eye_from_phantom, static_pose)


def _rigid_with_covariance(path, what, need_covariance=True):
    rec = read_transform_yaml(path)
    if rec.transform_type != "rigid":
        raise CalibrationError(f"{path}: {what} must be a rigid transform, got transform_type {rec.transform_type!r}")
    if need_covariance and rec.covariance is None:
        raise CalibrationError(f"{path}: {what} has no covariance (write it with 'register surface' / 'register "
                               "phantom', which store one)")
    return rec


def _static_tum(path, window, name, limits):
    traj = read_tum(path)
    return static_pose(traj.times, traj.T, window=window, n_hidden=traj.n_hidden, name=f"{path} ({name})",
                       max_translation_m=limits[0], max_rotation_rad=limits[1])


@dataclass
class HandEyeFromPhantomRun:
    """What the workflow did: ``result`` (:class:`HandEyeFromPhantom`), the static poses
    ``rig`` and ``phantom_marker`` (:class:`StaticPose` or None), ``out_path``, ``warnings``
    (frame names that do not fit the inputs' roles)."""

    result: HandEyeFromPhantom
    rig: StaticPose
    phantom_marker: StaticPose
    out_path: str
    warnings: list = field(default_factory=list)

    def summary(self):
        lines = [self.rig.summary("rig marker")]
        if self.phantom_marker is not None:
            lines.append(self.phantom_marker.summary("phantom marker"))
        lines += self.result.lines()
        lines += [f"warning: {w}" for w in self.warnings]
        lines.append(f"wrote {self.out_path}")
        return "\n".join(lines)


def hand_eye_from_phantom_files(rig_tum, surface_yaml, out_path, phantom_yaml=None, phantom_marker_tum=None,
                                registration_yaml=None, window=None, hand_eye_yaml=None, parent="microscope_marker",
                                child="left", max_spread_m=STATIC_MAX_TRANSLATION_M,
                                max_spread_rad=STATIC_MAX_ROTATION_RAD, n_samples=2000,
                                seed=0) -> HandEyeFromPhantomRun:
    """Read the inputs, compose X (:func:`hand_eye_from_phantom`), write its transform YAML
    (``parent`` → ``child``) to ``out_path``. Give ``phantom_yaml`` (T_tracker_phantom), or
    ``phantom_marker_tum`` and ``registration_yaml`` (T_phantommarker_phantom). window: (t0, t1)
    s for the TUM files; max_spread_m / max_spread_rad: the still-marker limits of
    :func:`static_pose`; hand_eye_yaml: an X to compare with (its covariance used when it has
    one). Returns a :class:`HandEyeFromPhantomRun`.
    """
    by_yaml = phantom_yaml is not None
    by_marker = phantom_marker_tum is not None or registration_yaml is not None
    if by_yaml == by_marker:
        raise CalibrationError("hand-eye-from-phantom: give the phantom's pose either as --phantom "
                               "T_tracker_phantom.yaml or as --phantom-marker MARKER.tum with --registration "
                               "T_phantommarker_phantom.yaml")
    if by_marker and (phantom_marker_tum is None or registration_yaml is None):
        raise CalibrationError("hand-eye-from-phantom: --phantom-marker and --registration go together")
    limits = (max_spread_m, max_spread_rad)
    rig = _static_tum(rig_tum, window, "rig marker", limits)
    surface = _rigid_with_covariance(surface_yaml, "T_cam_phantom")
    marker = None
    kw, warnings = {}, []
    if by_yaml:
        ph = _rigid_with_covariance(phantom_yaml, "T_tracker_phantom")
        if ph.parent != "tracker":
            warnings.append(f"{phantom_yaml}: parent frame {ph.parent!r}, not 'tracker': if the phantom was "
                            "registered in a marker's frame (register digitize --reference), give --phantom-marker "
                            f"MARKER.tum --registration {phantom_yaml} instead")
        T_ph, cov_ph = ph.matrix, ph.covariance
    else:
        marker = _static_tum(phantom_marker_tum, window, "phantom marker", limits)
        reg = _rigid_with_covariance(registration_yaml, "T_phantommarker_phantom")
        if reg.parent == "tracker":
            raise CalibrationError(f"{registration_yaml}: parent frame 'tracker': a registration in the tracker "
                                   f"frame is T_tracker_phantom, give it as --phantom {registration_yaml} (or "
                                   "digitise with --reference for a marker-frame registration)")
        T_ph, cov_ph = marker.T, marker.covariance
        kw = dict(T_marker_phantom=reg.matrix, cov_marker_phantom=reg.covariance)
    if hand_eye_yaml is not None:
        he = _rigid_with_covariance(hand_eye_yaml, "the hand-eye X", need_covariance=False)
        kw.update(X_compare=he.matrix, cov_compare=he.covariance)
    result = hand_eye_from_phantom(rig.T, rig.covariance, T_ph, cov_ph, surface.matrix, surface.covariance,
                                   frames=(parent, child), n_samples=n_samples, seed=seed, **kw)
    write_transform_yaml(out_path, result.to_record())
    return HandEyeFromPhantomRun(result=result, rig=rig, phantom_marker=marker, out_path=str(out_path),
                                 warnings=warnings)
