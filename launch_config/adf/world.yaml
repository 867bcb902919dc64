# AMBF world of the AMBF++ sample scene (ambf-2.0, ADF 1.0): one light, an overview camera and the
# tracked stereo microscope. Units: metres (the plugin's example scene has scale 1).
#
# microscope_left / microscope_right are commanded by the plugin (CameraCmd, position controller) from
# the tracked microscope marker through the hand-eye calibration; they have no `parent`, because AMBF
# applies a commanded camera pose in the parent's frame. Their initial pose here is only where they
# start. AMBF camera axes: x points back (away from `look at`), y to the image right, z up.
# `ambfpp plugin camera-adf left.yaml --into launch_config/adf/world.yaml` rewrites the block of the
# camera named by the YAML's `camera_name` with the calibrated field of view and resolution, in place
# (the rest of this file, comments included, is kept); a stereo YAML updates both cameras.
namespace: /ambf/env/
# Required: AMBF (afWorld::createFromAttribs, afFramework.cpp ~5670-5694) segfaults on a world with
# neither `environment:` nor `enclosure:`, and `enclosure:` alone crashes headless. An empty
# multibody loads in both modes (path relative to this file's folder).
environment: empty_environment.yaml
max iterations: 50
gravity: {x: 0.0, y: 0.0, z: -9.81}
lights: [light_top]
cameras: [main_camera, microscope_left, microscope_right]

light_top:
  namespace: lights/
  name: light_top
  location: {x: 0.0, y: 0.5, z: 2.5}
  direction: {x: 0.0, y: 0.0, z: -1.0}
  spot exponent: 0.3
  shadow quality: 0
  cutoff angle: 1.2

main_camera:                 # overview, not tracked
  namespace: cameras/
  name: main_camera
  location: {x: 0.55, y: 1.1, z: 1.45}
  look at: {x: -0.04, y: 0.48, z: 1.0}
  up: {x: 0.0, y: 0.0, z: 1.0}
  clipping plane: {near: 0.01, far: 10.0}
  field view angle: 0.7
  monitor: 0

microscope_left:             # tracked: /atracsys/Microscope/measured_cp · hand_eye_left.yaml
  namespace: cameras/
  name: microscope_left
  location: {x: -0.04, y: 0.48, z: 1.26}
  look at: {x: -0.04, y: 0.48, z: 1.0}
  up: {x: 0.0, y: 1.0, z: 0.0}
  clipping plane: {near: 0.01, far: 10.0}
  field view angle: 0.35
  monitor: 0
  publish image: false       # true: /ambf/env/cameras/microscope_left/ImageData (costs CPU under Xvfb)
  publish image interval: 5
  publish image resolution: {width: 640, height: 480}

microscope_right:            # tracked: same marker · hand_eye_right.yaml (X_left · T_left_right)
  namespace: cameras/
  name: microscope_right
  location: {x: -0.015, y: 0.48, z: 1.26}
  look at: {x: -0.015, y: 0.48, z: 1.0}
  up: {x: 0.0, y: 1.0, z: 0.0}
  clipping plane: {near: 0.01, far: 10.0}
  field view angle: 0.35
  monitor: 0
  publish image: false
  publish image interval: 5
  publish image resolution: {width: 640, height: 480}
