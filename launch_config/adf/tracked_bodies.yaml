# AMBF multibody (ambf-2.0, ADF 1.0) of the AMBF++ sample scene: the tracked tools and the phantom.
#
# Every body is mass 0 (kinematic): a position command from the plugin (RigidBodyCmd, TYPE_POSITION)
# then puts it exactly at the commanded pose and it stays there when the commands stop; a body with
# mass would be driven by AMBF's PD controller and sag under gravity (by m·g/P).
# The names are the plugin's object names (launch_config/config/scene.yaml); the body frames are:
#   drill    the drill's tip (T_post = pivot T_marker_tip): the burr at the origin, the shaft and
#            handle along -z (towards the marker, which is 0.18 m behind the tip in drill_tip.yaml)
#   pointer  the pointer's tip, the shaft along -z
#   phantom  the phantom's registration frame (T_tracker_phantom), a box centred on it
# Shapes are AMBF primitives (no mesh files); lengths in metres. `location` is only the start pose.
bodies: [BODY drill, BODY pointer, BODY phantom]
joints: []
namespace: /ambf/env/
ignore inter-collision: true

BODY drill:
  name: drill
  mass: 0.0
  location:
    position: {x: -0.04, y: 0.48, z: 1.2}
    orientation: {r: 3.14159265, p: 0.0, y: 0.0}
  compound shape:
    - shape: Sphere                       # burr, 6 mm
      geometry: {radius: 0.003}
      offset: {position: {x: 0.0, y: 0.0, z: 0.0}, orientation: {r: 0.0, p: 0.0, y: 0.0}}
    - shape: Cylinder                     # shaft
      geometry: {radius: 0.0015, height: 0.06, axis: z}
      offset: {position: {x: 0.0, y: 0.0, z: -0.03}, orientation: {r: 0.0, p: 0.0, y: 0.0}}
    - shape: Cylinder                     # handle
      geometry: {radius: 0.012, height: 0.12, axis: z}
      offset: {position: {x: 0.0, y: 0.0, z: -0.12}, orientation: {r: 0.0, p: 0.0, y: 0.0}}
  collision shape: Sphere
  collision geometry: {radius: 0.003}
  collision margin: 0.001
  color rgba: {r: 0.667, g: 0.698, b: 0.741, a: 1.0}
  passive: false
  publish children names: false
  publish joint names: false
  publish joint positions: false

BODY pointer:
  name: pointer
  mass: 0.0
  location:
    position: {x: 0.0, y: 0.48, z: 1.2}
    orientation: {r: 3.14159265, p: 0.0, y: 0.0}
  compound shape:
    - shape: Sphere                       # ball tip, 3 mm
      geometry: {radius: 0.0015}
      offset: {position: {x: 0.0, y: 0.0, z: 0.0}, orientation: {r: 0.0, p: 0.0, y: 0.0}}
    - shape: Cylinder                     # shaft
      geometry: {radius: 0.0015, height: 0.12, axis: z}
      offset: {position: {x: 0.0, y: 0.0, z: -0.06}, orientation: {r: 0.0, p: 0.0, y: 0.0}}
  collision shape: Sphere
  collision geometry: {radius: 0.0015}
  collision margin: 0.001
  color rgba: {r: 0.957, g: 0.631, b: 0.0, a: 1.0}
  passive: false
  publish children names: false
  publish joint names: false
  publish joint positions: false

BODY phantom:
  name: phantom
  mass: 0.0
  location:
    position: {x: -0.04, y: 0.48, z: 1.01}
    orientation: {r: 0.0, p: 0.0, y: 0.0}
  shape: Box
  geometry: {x: 0.12, y: 0.08, z: 0.04}
  collision shape: Box
  collision geometry: {x: 0.12, y: 0.08, z: 0.04}
  collision margin: 0.001
  color rgba: {r: 0.890, g: 0.855, b: 0.788, a: 1.0}
  passive: false
  publish children names: false
  publish joint names: false
  publish joint positions: false
