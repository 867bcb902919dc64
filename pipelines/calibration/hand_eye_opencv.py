"""OpenCV's hand-eye solvers on the toolkit's data and conventions: the baselines every hand-eye
result is compared with (``cv2`` is imported only when one runs).

``cv2.calibrateHandEye(R_gripper2base, t_gripper2base, R_target2cam, t_target2cam)`` takes
gripper2base = T_base_hand and target2cam = T_cam_target and returns cam2gripper = X.
``cv2.calibrateRobotWorldHandEye(R_world2cam, t_world2cam, R_base2gripper, t_base2gripper)``
takes world2cam = T_cam_target (OpenCV's "world" is our target), base2gripper = T_base_hand⁻¹, and
returns base2world = Z⁻¹ and gripper2cam = X⁻¹ (translations shaped (3, 1)).
"""

import numpy as np

from .. import geometry
from ..errors import CalibrationError
from .hand_eye import HandEyeResult, _prepare, closed_form_result

#: OpenCV's AX = XB methods (calibrateHandEye) and AX = ZB methods (calibrateRobotWorldHandEye)
CV_HAND_EYE = {"tsai": "CALIB_HAND_EYE_TSAI", "park": "CALIB_HAND_EYE_PARK", "horaud": "CALIB_HAND_EYE_HORAUD",
               "andreff": "CALIB_HAND_EYE_ANDREFF", "daniilidis": "CALIB_HAND_EYE_DANIILIDIS"}
CV_ROBOT_WORLD = {"shah": "CALIB_ROBOT_WORLD_HAND_EYE_SHAH", "li": "CALIB_ROBOT_WORLD_HAND_EYE_LI"}


def _cv_split(T):
    return [np.ascontiguousarray(M[:3, :3]) for M in T], [np.ascontiguousarray(M[:3, 3:4]) for M in T]


def opencv_hand_eye(T_base_hand: np.ndarray, T_cam_target: np.ndarray, method: str = "park",
                    measured: str = "cam_target") -> HandEyeResult:
    """X = T_hand_cam from OpenCV's ``cv2.calibrateHandEye`` on the same data (Z fitted to X).

    Inputs (N, 4, 4), metres. method: one of tsai, park, horaud, andreff, daniilidis. measured: the
    frame of the reported residuals (:func:`pipelines.calibration.hand_eye.pose_residuals`).
    Returns a :class:`HandEyeResult` (no covariance).
    """
    import cv2
    if method not in CV_HAND_EYE:
        raise CalibrationError(f"opencv hand-eye: method must be one of {', '.join(CV_HAND_EYE)}, got {method!r}")
    H, E, motions = _prepare(T_base_hand, T_cam_target, f"opencv-{method}")
    R, t = cv2.calibrateHandEye(*_cv_split(H), *_cv_split(E), method=getattr(cv2, CV_HAND_EYE[method]))
    X = geometry.make_transform(geometry.nearest_rotation(R), np.asarray(t).reshape(3))
    return closed_form_result(H, E, X, f"opencv-{method}", len(H) * (len(H) - 1) // 2, measured=measured)


def opencv_robot_world_hand_eye(T_base_hand: np.ndarray, T_cam_target: np.ndarray, method: str = "shah",
                                measured: str = "cam_target") -> HandEyeResult:
    """X = T_hand_cam and Z = T_base_target from OpenCV's ``cv2.calibrateRobotWorldHandEye``.

    Inputs (N, 4, 4), metres. method: shah or li. measured: as :func:`opencv_hand_eye`.
    Returns a :class:`HandEyeResult` (no covariance).
    """
    import cv2
    if method not in CV_ROBOT_WORLD:
        raise CalibrationError(f"opencv robot-world: method must be one of {', '.join(CV_ROBOT_WORLD)}, "
                               f"got {method!r}")
    H, E, _ = _prepare(T_base_hand, T_cam_target, f"opencv-{method}")
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        *_cv_split(E), *_cv_split(geometry.invert_transform(H)), method=getattr(cv2, CV_ROBOT_WORLD[method]))
    Zinv = geometry.make_transform(geometry.nearest_rotation(R_bw), np.asarray(t_bw).reshape(3))
    Xinv = geometry.make_transform(geometry.nearest_rotation(R_gc), np.asarray(t_gc).reshape(3))
    return closed_form_result(H, E, geometry.invert_transform(Xinv), f"opencv-{method}", 0,
                              Z=geometry.invert_transform(Zinv), measured=measured)
