# AMBF environment of the AMBF++ sample scene: an empty multibody (ambf-2.0, ADF 1.0).
#
# world.yaml names this file under `environment:`. AMBF needs one of `environment:` / `enclosure:`
# in a world ADF: afWorld::createFromAttribs (afFramework.cpp ~5670) leaves its environment model
# unset otherwise and then calls envModel->addLight (~5694), a segfault with and without the GUI;
# `enclosure:` alone still crashes headless (`ambf_simulator -g false`: its default world loads
# shaders without a GL context). An empty multibody loads in both modes. The file must hold at
# least one key: AMBF's loadModelAttribs (adf_loader_1_0.cpp) refuses a YAML document that is null
# (an empty or comment-only file), and the world is then loaded without an environment again.
# The tracked bodies live in tracked_bodies.yaml (the launch file's multibody 0), not here, so they
# are not created twice.
bodies: []
joints: []
namespace: /ambf/env/
