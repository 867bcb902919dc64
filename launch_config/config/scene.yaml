# Example scene of the AMBF++ plugin: every key is documented in launch_config/README.md.
# Transform files are resolved against this folder; the ones shipped here hold example values
# (each file's `note` says which ambfpp command makes the real one).
#
#   T_world_obj = S(scale) · T_world_tracker · T_pre · T_input · T_post   [· OpenCV→AMBF camera axes]
#
# The AMBF scene (ADF) must hold mass-0 (kinematic) bodies named drill, pointer and phantom, and
# cameras microscope_left / microscope_right (`ambfpp plugin camera-adf` writes their blocks;
# cameras exist only when AMBF runs with its GUI, e.g. under Xvfb).

world:
  T_world_tracker: world_tracker.yaml   # tracker → AMBF world registration (rigid, metres)
  scale: 1.0                            # AMBF units per metre: 10 for a world modelled in decimetres

future_margin_s: 1       # an input stamped more than this ahead of the node's clock is refused ("future")
rate_hz: 50              # every object's last pose is re-sent this often (AMBF's watchdog drops a command after 0.5 s)
status_rate_hz: 1        # JSON status on /ambfpp_plugin/status and diagnostic_msgs/DiagnosticArray on /diagnostics
log_period_s: 5          # one log line per object this often (0: off)
namespace: /ambf/env/    # AMBF's topic prefix
tf: false                # true (or {parent_frame: world}) also broadcasts the poses on /tf

objects:
  drill:                                   # AMBF body 'drill': the drill's tip frame
    kind: body
    topic: /atracsys/Drill/measured_cp     # Atracsys bridge: T_tracker_drillmarker, stamp 0 = hidden
    T_post: drill_tip.yaml                 # pivot calibration T_drillmarker_tip

  pointer:                                 # AMBF body 'pointer': the pointer's tip frame
    kind: body
    topic: /atracsys/Pointer/measured_cp
    T_post: pointer_tip.yaml               # pivot calibration T_pointermarker_tip

  phantom:                                 # AMBF body 'phantom': fixed, from the phantom registration
    kind: body
    pose: phantom_tracker.yaml             # T_tracker_phantom (ambfpp register phantom); sent continuously

  microscope_left:                         # AMBF camera 'microscope_left'
    kind: camera
    topic: /atracsys/Microscope/measured_cp
    T_post: hand_eye_left.yaml             # hand-eye X = T_microscopemarker_leftcamera (OpenCV camera frame)
    optical_frame: opencv                  # the node turns the OpenCV frame into AMBF's camera frame
    calibration: microscope_left_camera.yaml   # intrinsics → sensor_msgs/CameraInfo on .../microscope_left/camera_info
    camera_info_frame: microscope_left_optical # its frame_id (OpenCV optical frame; on /tf when tf is on)

  microscope_right:                        # AMBF camera 'microscope_right', same marker
    kind: camera
    topic: /atracsys/Microscope/measured_cp
    T_post: hand_eye_right.yaml            # X_left · T_left_right (stereo extrinsics)
    calibration: microscope_right_camera.yaml  # P[0][3] = -fx · baseline, as camera_calibration writes a stereo pair
