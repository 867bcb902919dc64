# AMBF++ desktop image: AMBF + the AMBF++ plugin on a virtual display, seen through noVNC.
#
# AMBF_IMAGE (required build argument) is an image that already holds AMBF, branch ambf-2.0, built,
# and ROS Noetic (Ubuntu 20.04), e.g. the one AMBF's own recipe builds (WPI-AIM/ambf, file
# docker/noetic/Dockerfile: FROM ros:noetic-ros-base, AMBF built in /home/admin/ambf):
#
#   git clone -b ambf-2.0 https://github.com/WPI-AIM/ambf.git && cd ambf
#   docker build -t ambf:noetic-2.0 -f docker/noetic/Dockerfile .
#
# This project ships no recipe that builds AMBF. The build checks the base image first (ROS Noetic
# at ROS_SETUP, ambf_simulator on PATH once AMBF_BIN_DIR is added, its libraries found) and stops
# with a message if it is not what it should be. Then it adds Xvfb, xauth, x11vnc, noVNC +
# websockify and openbox (Ubuntu packages), a Python 3.11 environment with the toolkit (the
# image's own python3 is 3.8; the toolkit needs >= 3.11; Noetic's rospy is pure Python and is
# used from /opt/ros/noetic through PYTHONPATH), and docker/entrypoint.sh.
#
#   docker build --build-arg AMBF_IMAGE=ambf:noetic-2.0 -t ambfpp-desktop -f docker/Dockerfile .
#   docker run --rm --init -e VNC_PASSWORD=... -p 127.0.0.1:6080:6080 ambfpp-desktop
#
# (or docker/compose.yaml; see docker/README.md). noVNC listens on 6080 inside the container.
ARG AMBF_IMAGE
FROM ${AMBF_IMAGE}

# Where the base image keeps AMBF and ROS (defaults: AMBF's docker/noetic/Dockerfile).
ARG AMBF_BIN_DIR=/home/admin/ambf/bin/lin-x86_64
ARG AMBF_SETUP=/home/admin/ambf/build/devel/setup.bash
ARG ROS_SETUP=/opt/ros/noetic/setup.bash
ENV PATH=${AMBF_BIN_DIR}:${PATH} \
    AMBF_SETUP=${AMBF_SETUP} \
    ROS_SETUP=${ROS_SETUP}
SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# 1. The base image must be AMBF + ROS Noetic: fail here, before anything is installed.
RUN test -f "$ROS_SETUP" || { echo "error: no ROS setup file at ROS_SETUP=$ROS_SETUP: AMBF_IMAGE must have ROS Noetic (see the top of docker/Dockerfile)" >&2; exit 1; }; \
    set +u; source "$ROS_SETUP"; if [ -f "$AMBF_SETUP" ]; then source "$AMBF_SETUP"; fi; set -u; \
    [ "${ROS_DISTRO:-}" = noetic ] || { echo "error: ROS_DISTRO is '${ROS_DISTRO:-}', expected noetic" >&2; exit 1; }; \
    command -v ambf_simulator >/dev/null || { echo "error: ambf_simulator is not on PATH (looked in AMBF_BIN_DIR=$AMBF_BIN_DIR too): AMBF_IMAGE must hold a built AMBF ambf-2.0; pass --build-arg AMBF_BIN_DIR=<folder of ambf_simulator>" >&2; exit 1; }; \
    missing=$(ldd "$(command -v ambf_simulator)" | grep 'not found' || true); \
    [ -z "$missing" ] || { echo "error: ambf_simulator cannot find its libraries: $missing (set AMBF_SETUP)" >&2; exit 1; }; \
    echo "AMBF: $(command -v ambf_simulator), ROS $ROS_DISTRO"

# 2. The desktop: virtual display, window manager, VNC server, noVNC.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        xvfb xauth x11vnc novnc websockify openbox fonts-dejavu-core ca-certificates python3-pip \
    && rm -rf /var/lib/apt/lists/* \
    && test -f /usr/share/novnc/vnc.html

# 3. Python 3.11 for the toolkit, made by uv (a standalone CPython build, tkinter included).
ENV UV_PYTHON_INSTALL_DIR=/opt/ambfpp/python \
    AMBFPP_PYTHON=/opt/ambfpp/venv/bin/python
RUN python3 -m pip install --no-cache-dir uv \
    && uv python install 3.11 \
    && uv venv --python 3.11 /opt/ambfpp/venv

# 4. The project (its plugin, launch files, sample scene and the entrypoint).
COPY pyproject.toml README.md /opt/ambfpp/src/
COPY pipelines /opt/ambfpp/src/pipelines
COPY ambf_plugin /opt/ambfpp/src/ambf_plugin
COPY launch_config /opt/ambfpp/src/launch_config
COPY docker /opt/ambfpp/src/docker
RUN uv pip install --python "$AMBFPP_PYTHON" --no-cache /opt/ambfpp/src rospkg catkin_pkg \
    && chmod +x /opt/ambfpp/src/docker/entrypoint.sh \
    && set +u && source "$ROS_SETUP" && set -u \
    && "$AMBFPP_PYTHON" -c "import rospy, ambf_plugin.node, ambf_plugin.status_view, tkinter; print('plugin python ok')"

# noVNC must listen on the container's interface for a port mapping to reach it; compose binds the
# host side to 127.0.0.1. VNC itself (x11vnc) stays on the container's loopback.
ENV NOVNC_LISTEN=0.0.0.0 \
    NOVNC_PORT=6080 \
    LOG_DIR=/var/log/ambfpp
EXPOSE 6080
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s CMD bash -c 'exec 3<>/dev/tcp/127.0.0.1/6080'
WORKDIR /opt/ambfpp/src
ENTRYPOINT ["/opt/ambfpp/src/docker/entrypoint.sh"]
