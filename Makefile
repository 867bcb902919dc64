# AMBF++ — everything the project needs is installed from here.
#   make setup   Debian packages (if missing) + .venv + pip install -e '.[dev]'  (idempotent)
#   make test    the test suite
#   make demo    the whole chain on the sample rig session, report under out/demo/
#   make bench   benchmarks; they print figures, nothing is asserted
#   make check-install   a non-editable `pip install .` in a fresh venv runs `ambfpp demo` (.ci/check_install)
#   make test-desktop   Debian desktop packages (xvfb, x11vnc, novnc, chromium, ...) + the VNC browser test
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# Debian 12 packages of ../shared/STACK.md: rospy without catkin, OSMesa, libusb for open3d.
APT_PACKAGES := python3-venv python3-rospy python3-rosmaster python3-roslaunch \
  python3-rosbag python3-message-filters python3-genpy python3-genmsg python3-std-msgs \
  python3-geometry-msgs python3-sensor-msgs python3-rostopic ros-std-msgs \
  python3-tf2-msgs ros-geometry-msgs ros-sensor-msgs libosmesa6 libusb-1.0-0

.PHONY: setup apt test demo bench clean check-install

setup: apt $(STAMP)

apt:
	@missing=$$(for p in $(APT_PACKAGES); do \
	    dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q 'install ok installed' || echo $$p; \
	  done); \
	if [ -n "$$missing" ]; then \
	  echo "apt: installing" $$missing; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  log=$$(mktemp); \
	  { $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    $$SUDO apt-get install -y -qq --no-install-recommends $$missing; } >$$log 2>&1 \
	    || { cat $$log; echo "apt: install failed (log above)"; exit 1; }; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

test: setup
	MPLBACKEND=Agg $(PY) -m pytest -q

demo: setup
	MPLBACKEND=Agg $(VENV)/bin/ambfpp demo --out out/demo

# needs the Debian packages (python3-venv) only: the fresh venv installs its own wheels
check-install: apt
	bash .ci/check_install

bench: setup
	$(PY) bench/registration.py
	$(PY) bench/calibration.py
	$(PY) bench/startup.py
	$(PY) bench/dataset.py
	$(PY) bench/render.py
	$(PY) bench/plugin_latency.py

# The VNC-in-a-browser test (tests/test_desktop.py): docker/entrypoint.sh --desktop-only on a
# private display, noVNC opened in headless Chromium. It reuses the `apt` recipe above with this
# package list (apt-get runs only for what is missing); the stamp skips even that check next time.
DESKTOP_APT_PACKAGES := xvfb xauth x11vnc novnc websockify openbox python3-tk chromium fonts-dejavu-core
DESKTOP_STAMP := $(VENV)/.desktop-stamp

.PHONY: desktop-deps test-desktop

desktop-deps: setup $(DESKTOP_STAMP)

$(DESKTOP_STAMP): $(STAMP) Makefile
	@$(MAKE) --no-print-directory apt APT_PACKAGES='$(DESKTOP_APT_PACKAGES)'
	@touch $@

# AMBFPP_DESKTOP_REQUIRED=1: a missing desktop package fails the test instead of skipping it.
test-desktop: setup desktop-deps
	AMBFPP_DESKTOP_REQUIRED=1 MPLBACKEND=Agg $(PY) -m pytest -q tests/test_desktop.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis datasets/.cache
