# AMBF++ desktop: AMBF, the plugin and synthetic tracker poses on a virtual display, in a browser.
#
#   export AMBF_IMAGE=ambf:noetic-2.0          # an AMBF ambf-2.0 + ROS Noetic image (docker/README.md)
#   export VNC_PASSWORD='choose-one'           # required; VNC uses its first 8 characters
#   docker compose -f docker/compose.yaml up --build
#   open http://127.0.0.1:6080/vnc.html?autoconnect=true&resize=scale
#
# The port is published on the host's loopback only (127.0.0.1): to reach it from another machine,
# use an SSH tunnel (ssh -L 6080:127.0.0.1:6080 host) rather than binding it to 0.0.0.0.
services:
  ambfpp:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        AMBF_IMAGE: ${AMBF_IMAGE:?set AMBF_IMAGE to an image with AMBF ambf-2.0 and ROS Noetic (docker/README.md)}
    image: ambfpp-desktop
    environment:
      VNC_PASSWORD: ${VNC_PASSWORD:?set VNC_PASSWORD (the VNC password; only its first 8 characters count)}
      GEOMETRY: ${GEOMETRY:-1280x800}
      REPLAY_RATE: ${REPLAY_RATE:-1}
    ports:
      - "127.0.0.1:${NOVNC_HOST_PORT:-6080}:6080"
    init: true               # reaps any orphaned grandchild; the entrypoint stops its own children
    shm_size: 512m           # AMBF's renderer under Xvfb (Mesa) uses shared memory
    stop_grace_period: 15s
