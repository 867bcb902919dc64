# AMBF (ambf-2.0) launch file of the AMBF++ sample scene. Run from anywhere:
#
#   ambf_simulator --launch_file launch_config/adf/launch.yaml -l 0
#
# Relative paths are resolved against this file's folder. `-l 0` loads multibody config 0 below.
# The bodies and cameras carry the names of the plugin's example scene (launch_config/config/scene.yaml):
# bodies drill, pointer, phantom (mass 0: kinematic, placed exactly where the plugin commands them) and
# cameras microscope_left / microscope_right (in world.yaml; they exist only when AMBF runs with its GUI).
world config: world.yaml
color config: colors.yaml                  # required by AMBF's launch-file loader (ADF 1.0), even when unused
input devices config: input_devices.yaml   # required by the loader too; this scene has no input device
multibody configs:
  - tracked_bodies.yaml   # 0: drill, pointer, phantom
