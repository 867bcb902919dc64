"""AMBF++ pipelines: calibration, registration, rendering and dataset tools.

Pure Python on numpy/scipy (and, where a stage needs them, OpenCV, open3d, pyrender,
h5py). Never imports rospy; the ROS side lives in ``ambf_plugin``.
Conventions (transforms ``T_a_b``, metres, quaternions xyzw) are written once, in
:mod:`pipelines.geometry`.
"""

__version__ = "0.1.0"
