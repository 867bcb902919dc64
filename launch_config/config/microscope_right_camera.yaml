# Example intrinsics of the right microscope camera (ROS camera_calibration YAML):
# replace with the file `ambfpp calibrate camera` (or `calibrate stereo`) writes. The plugin publishes it as
# sensor_msgs/CameraInfo on /ambf/env/cameras/microscope_right/camera_info; P[0][3] = -fx * baseline (0.024 m, from the hand-eye files).
image_width: 1920
image_height: 1080
camera_name: microscope_right
camera_matrix:
  rows: 3
  cols: 3
  data: [2250.0, 0.0, 959.5, 0.0, 2250.0, 539.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [2250.0, 0.0, 959.5, -54.0, 0.0, 2250.0, 539.5, 0.0, 0.0, 0.0, 1.0, 0.0]
