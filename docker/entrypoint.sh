#!/usr/bin/env bash
# AMBF++ desktop: a virtual display seen through VNC in a browser, with AMBF and the plugin on it.
#
#   docker/entrypoint.sh [--desktop-only] [--no-ambf] [--no-password] [--image PNG] [--help]
#
# Starts, in order: Xvfb (display :DISPLAY_NUM), a window manager (openbox or fluxbox), x11vnc
# (127.0.0.1:VNC_PORT only, password from VNC_PASSWORD) and noVNC (websockify serving noVNC's page
# on NOVNC_LISTEN:NOVNC_PORT). Then, unless --desktop-only:
#   * a ROS master, if none answers at ROS_MASTER_URI (rosmaster --core);
#   * AMBF with the sample scene (launch_config/adf/launch.yaml), if ambf_simulator is on PATH;
#   * the AMBF++ plugin (python -m ambf_plugin.node --config SCENE);
#   * `ambfpp replay --loop` of synthetic tracker poses (launch_config/adf/make_sample_poses.py);
#   * the status view (python -m ambf_plugin.status_view), showing the plugin's ~status.
# Without AMBF (or with --no-ambf) the plugin still runs and the status view shows what it commands;
# without ROS the status view shows the title and a preview image (--image / PREVIEW_IMAGE).
# --desktop-only: the display, window manager, VNC, noVNC and the status view (no ROS, no AMBF).
#
# It runs the same in the docker image (docker/Dockerfile) and on Debian 12 with Debian's xvfb,
# xauth, x11vnc, novnc, websockify, openbox and python3-tk packages. Every process it starts is
# stopped when it exits (SIGTERM, SIGINT, or one of the essential processes ending). It prints
# where to point the browser, then "ambfpp-desktop: ready". Environment (defaults in brackets):
#
#   VNC_PASSWORD              the VNC password (required unless VNC_PASSWORD_FILE; VNC uses only its first
#                             8 characters). Read once, then removed: the script re-executes itself without
#                             it, so no process it runs (nor the script itself) has it in its environment;
#                             x11vnc gets it in a private file that it deletes once read
#   VNC_PASSWORD_FILE         a file whose first line is the password (e.g. a docker secret), instead
#   VNC_INSECURE_NO_PASSWORD  1: allow starting without a password (same as --no-password)
#   DISPLAY_NUM [:1]  GEOMETRY [1280x800]  DEPTH [24]  VNC_PORT [5901]  NOVNC_PORT [6080]
#   NOVNC_LISTEN [127.0.0.1]  (the docker image sets 0.0.0.0: a container's port mapping needs it)
#   NOVNC_WEB [/usr/share/novnc]  WINDOW_MANAGER [auto: openbox, fluxbox; none: no manager]
#   LOG_DIR [a temporary folder, removed at exit]: one log file per process
#   AMBFPP_PYTHON [the checkout's .venv/bin/python, else python3]  PREVIEW_IMAGE  STATUS_VIEW [1]
#   ROS_SETUP [/opt/ros/noetic/setup.bash if present]  AMBF_SETUP: shell files sourced first
#   ROS_MASTER_URI [http://127.0.0.1:11311]  SCENE [launch_config/config/scene.yaml]
#   AMBF_SIMULATOR [ambf_simulator]  AMBF_LAUNCH [launch_config/adf/launch.yaml]  AMBF_LOAD [0]
#   AMBF_ARGS (extra ambf_simulator arguments)  REPLAY_RATE [1]
set -euo pipefail

PROG=ambfpp-desktop
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)

log() { printf '%s: %s\n' "$PROG" "$*"; }
warn() { printf '%s: warning: %s\n' "$PROG" "$*" >&2; }
die() { printf '%s: error: %s\n' "$PROG" "$*" >&2; exit 2; }
usage() { sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed -e '$d' -e 's/^# \{0,1\}//'; }

# ----------------------------------------------------------------------------- arguments
ARGS=("$@")
MODE=full
NO_PASSWORD=${VNC_INSECURE_NO_PASSWORD:-0}
IMAGE=${PREVIEW_IMAGE:-}
USE_AMBF=1
while [ $# -gt 0 ]; do
    case $1 in
        --desktop-only) MODE=desktop ;;
        --no-ambf) USE_AMBF=0 ;;
        --no-password) NO_PASSWORD=1 ;;
        --image) [ $# -ge 2 ] || die "--image needs a file"; IMAGE=$2; shift ;;
        --image=*) IMAGE=${1#--image=} ;;
        -h|--help) usage; exit 0 ;;
        *) die "unknown argument '$1' (see --help)" ;;
    esac
    shift
done

# The password: into a private file, out of every environment, before anything else runs.
# /proc/<pid>/environ shows the environment a process was started with, whatever `unset` does later,
# so a password given in VNC_PASSWORD is written to a mode-600 file and the script re-executes
# itself (same pid) without it; the new run reads the file into a shell variable (never exported)
# and deletes it. Only x11vnc ever gets the password, in its own file ($RUN/vncpass, below).
VNC_PW=""
if [ -n "${AMBFPP_VNC_PASSFILE:-}" ]; then            # our own re-execution
    passfile=$AMBFPP_VNC_PASSFILE
    unset AMBFPP_VNC_PASSFILE
    [ -f "$passfile" ] && [ -O "$passfile" ] || die "internal: password file $passfile is missing or not ours"
    IFS= read -r VNC_PW <"$passfile" || [ -n "$VNC_PW" ]
    rm -f "$passfile"
    unset passfile
elif [ -n "${VNC_PASSWORD:-}" ]; then
    passfile=$(umask 077 && mktemp "${TMPDIR:-/tmp}/ambfpp-vncpass.XXXXXX") || die "cannot make a private file for the VNC password in ${TMPDIR:-/tmp}"
    printf '%s\n' "$VNC_PASSWORD" >"$passfile"
    unset VNC_PASSWORD
    export AMBFPP_VNC_PASSFILE=$passfile
    exec "${BASH:-bash}" "${BASH_SOURCE[0]}" "${ARGS[@]}"
elif [ -n "${VNC_PASSWORD_FILE:-}" ]; then
    [ -r "$VNC_PASSWORD_FILE" ] || die "VNC_PASSWORD_FILE: cannot read '$VNC_PASSWORD_FILE'"
    IFS= read -r VNC_PW <"$VNC_PASSWORD_FILE" || [ -n "$VNC_PW" ]
fi
unset VNC_PASSWORD

# The password is checked before anything starts.
if [ -z "$VNC_PW" ]; then
    [ "$NO_PASSWORD" = 1 ] || die "VNC_PASSWORD is not set: give a VNC password (VNC_PASSWORD or VNC_PASSWORD_FILE; only its first 8 characters count), or start with --no-password / VNC_INSECURE_NO_PASSWORD=1 to let anyone who reaches the port in"
    warn "no VNC password: anyone who can reach the noVNC port gets the desktop"
elif [ ${#VNC_PW} -gt 8 ]; then
    warn "VNC authentication uses only the first 8 characters of VNC_PASSWORD"
fi

DISPLAY_NUM=${DISPLAY_NUM:-:1}
DISPLAY_NUM=${DISPLAY_NUM#:}
GEOMETRY=${GEOMETRY:-1280x800}
DEPTH=${DEPTH:-24}
VNC_PORT=${VNC_PORT:-5901}
NOVNC_PORT=${NOVNC_PORT:-6080}
NOVNC_LISTEN=${NOVNC_LISTEN:-127.0.0.1}
NOVNC_WEB=${NOVNC_WEB:-/usr/share/novnc}
WINDOW_MANAGER=${WINDOW_MANAGER:-auto}
STATUS_VIEW=${STATUS_VIEW:-1}
SCENE=${SCENE:-$REPO/launch_config/config/scene.yaml}
AMBF_SIMULATOR=${AMBF_SIMULATOR:-ambf_simulator}
AMBF_LAUNCH=${AMBF_LAUNCH:-$REPO/launch_config/adf/launch.yaml}
AMBF_LOAD=${AMBF_LOAD:-0}
REPLAY_RATE=${REPLAY_RATE:-1}

[[ $DISPLAY_NUM =~ ^[0-9]+$ ]] || die "DISPLAY_NUM must be a display number like :1, got '$DISPLAY_NUM'"
[[ $GEOMETRY =~ ^[0-9]+x[0-9]+$ ]] || die "GEOMETRY must look like 1280x800, got '$GEOMETRY'"
for p in VNC_PORT NOVNC_PORT; do
    [[ ${!p} =~ ^[0-9]+$ ]] && [ "${!p}" -ge 1 ] && [ "${!p}" -le 65535 ] || die "$p must be a TCP port, got '${!p}'"
done

missing=()
for c in Xvfb:xvfb x11vnc:x11vnc websockify:websockify; do
    command -v "${c%%:*}" >/dev/null 2>&1 || missing+=("${c#*:}")
done
[ -f "$NOVNC_WEB/vnc.html" ] || missing+=("novnc (no $NOVNC_WEB/vnc.html; set NOVNC_WEB)")
[ ${#missing[@]} -eq 0 ] || die "missing: ${missing[*]} (Debian/Ubuntu packages; see docker/README.md)"

if [ -n "${AMBFPP_PYTHON:-}" ]; then PY=$AMBFPP_PYTHON
elif [ -x "$REPO/.venv/bin/python" ]; then PY=$REPO/.venv/bin/python
else PY=python3
fi
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"

# ----------------------------------------------------------------------------- processes
RUN=""
PIDS=() NAMES=() CRITICAL=() LOGS=() ENDED=()
TICK_PID=""

# start NAME CRITICAL COMMAND...: run COMMAND in its own session (so its children are stopped with
# it), output to LOG_DIR/NAME.log. CRITICAL=1: its end stops everything.
start() {
    local name=$1 critical=$2
    shift 2
    local logfile="$LOG_DIR/$name.log"
    if command -v setsid >/dev/null 2>&1; then
        setsid "$@" >"$logfile" 2>&1 </dev/null &
    else
        "$@" >"$logfile" 2>&1 </dev/null &
    fi
    PIDS+=("$!") NAMES+=("$name") CRITICAL+=("$critical") LOGS+=("$logfile") ENDED+=(0)
}

alive() { kill -0 "$1" 2>/dev/null; }

# stop_all: SIGTERM to every process group (newest first), SIGKILL to what is left after 5 s.
stop_all() {
    local i deadline
    [ -z "$TICK_PID" ] || kill "$TICK_PID" 2>/dev/null || true
    for ((i = ${#PIDS[@]} - 1; i >= 0; i--)); do
        kill -TERM -- "-${PIDS[i]}" 2>/dev/null || kill -TERM "${PIDS[i]}" 2>/dev/null || true
    done
    deadline=$((SECONDS + 5))
    for i in "${!PIDS[@]}"; do
        while { alive "-${PIDS[i]}" || alive "${PIDS[i]}"; } && [ $SECONDS -lt $deadline ]; do sleep 0.05; done
    done
    for i in "${!PIDS[@]}"; do
        if alive "-${PIDS[i]}" || alive "${PIDS[i]}"; then
            warn "${NAMES[i]} did not stop within 5 s; killing it"
            kill -KILL -- "-${PIDS[i]}" 2>/dev/null || kill -KILL "${PIDS[i]}" 2>/dev/null || true
        fi
    done
    wait 2>/dev/null || true
}

cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    if [ ${#PIDS[@]} -gt 0 ]; then
        log "stopping ${NAMES[*]}"
        stop_all
    fi
    [ -z "$RUN" ] || rm -rf "$RUN"
    exit "$rc"
}

show_log() {  # the last lines of a process's log, on stderr
    [ -s "$2" ] || return 0
    printf '%s: last lines of %s:\n' "$PROG" "$2" >&2
    tail -n 20 "$2" | sed 's/^/    /' >&2
}

# listening PORT: some socket listens on TCP PORT (IPv4 or IPv6) in this network namespace.
listening() {
    local hex
    hex=$(printf ':%04X' "$1")
    awk -v p="$hex" '$4 == "0A" && toupper(substr($2, length($2) - 4)) == p { f = 1 } END { exit !f }' \
        /proc/net/tcp /proc/net/tcp6 2>/dev/null
}

# wait_for WHAT TIMEOUT_S PID TEST...: poll TEST every 50 ms until it succeeds; fail if PID ends.
wait_for() {
    local what=$1 timeout=$2 pid=$3 i
    shift 3
    for ((i = 0; i < timeout * 20; i++)); do
        "$@" && return 0
        if ! alive "$pid"; then
            local j=$((${#PIDS[@]} - 1))
            show_log "${NAMES[j]}" "${LOGS[j]}"
            die "$what: the process ended before it was ready"
        fi
        sleep 0.05
    done
    die "$what: not ready after $timeout s"
}

trap cleanup EXIT
trap 'exit 143' TERM
trap 'exit 130' INT

RUN=$(mktemp -d "${TMPDIR:-/tmp}/ambfpp-desktop.XXXXXX")
LOG_DIR=${LOG_DIR:-$RUN/logs}
# x11vnc reads the password from this file (not its command line, where ps shows it) and deletes it
vnc_auth=(-nopw)
if [ -n "$VNC_PW" ]; then
    (umask 077 && printf '%s\n' "$VNC_PW" >"$RUN/vncpass")
    vnc_auth=(-passwdfile "rm:$RUN/vncpass")
fi
unset VNC_PW
mkdir -p "$LOG_DIR"

# ----------------------------------------------------------------------------- display
if [ -e "/tmp/.X11-unix/X$DISPLAY_NUM" ] || [ -e "/tmp/.X$DISPLAY_NUM-lock" ]; then
    die "display :$DISPLAY_NUM is in use (/tmp/.X11-unix/X$DISPLAY_NUM or /tmp/.X$DISPLAY_NUM-lock exists); set DISPLAY_NUM, or remove a stale lock"
fi
for p in "$VNC_PORT" "$NOVNC_PORT"; do
    ! listening "$p" || die "TCP port $p is in use (set VNC_PORT / NOVNC_PORT)"
done

xargs_auth=()
if command -v xauth >/dev/null 2>&1; then
    export XAUTHORITY="$RUN/Xauthority"
    (umask 077 && : >"$XAUTHORITY")
    cookie=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
    xauth -q -f "$XAUTHORITY" add ":$DISPLAY_NUM" MIT-MAGIC-COOKIE-1 "$cookie"
    unset cookie
    xargs_auth=(-auth "$XAUTHORITY")
else
    warn "xauth not found (Debian package xauth): any local user can connect to display :$DISPLAY_NUM"
fi
start xvfb 1 Xvfb ":$DISPLAY_NUM" -screen 0 "${GEOMETRY}x${DEPTH}" -nolisten tcp -noreset "${xargs_auth[@]}"
wait_for "Xvfb on :$DISPLAY_NUM" 10 "${PIDS[-1]}" test -S "/tmp/.X11-unix/X$DISPLAY_NUM"
export DISPLAY=":$DISPLAY_NUM"

if [ "$WINDOW_MANAGER" = auto ]; then
    WINDOW_MANAGER=none
    for wm in openbox fluxbox; do
        if command -v "$wm" >/dev/null 2>&1; then WINDOW_MANAGER=$wm; break; fi
    done
    [ "$WINDOW_MANAGER" != none ] || warn "no window manager found (openbox or fluxbox): windows get no frames"
fi
if [ "$WINDOW_MANAGER" != none ]; then
    start wm 0 "$WINDOW_MANAGER"
fi

# ----------------------------------------------------------------------------- VNC + noVNC
start x11vnc 1 x11vnc -display ":$DISPLAY_NUM" "${xargs_auth[@]}" -rfbport "$VNC_PORT" -localhost -noipv6 \
    -forever -shared -noxdamage -norc -desktop "AMBF++" "${vnc_auth[@]}"
wait_for "x11vnc on 127.0.0.1:$VNC_PORT" 15 "${PIDS[-1]}" listening "$VNC_PORT"

start novnc 1 websockify --web "$NOVNC_WEB" "$NOVNC_LISTEN:$NOVNC_PORT" "127.0.0.1:$VNC_PORT"
wait_for "noVNC on $NOVNC_LISTEN:$NOVNC_PORT" 15 "${PIDS[-1]}" listening "$NOVNC_PORT"

# ----------------------------------------------------------------------------- ROS, AMBF, plugin
source_quietly() {  # ROS setup files use unset variables
    set +u
    # shellcheck disable=SC1090
    source "$1"
    set -u
}

status_args=(--title "AMBF++")
[ -z "$IMAGE" ] || status_args+=(--image "$IMAGE")

if [ "$MODE" = desktop ]; then
    status_args+=(--no-ros)
else
    if [ -z "${ROS_SETUP:-}" ] && [ -f /opt/ros/noetic/setup.bash ]; then ROS_SETUP=/opt/ros/noetic/setup.bash; fi
    [ -z "${ROS_SETUP:-}" ] || source_quietly "$ROS_SETUP"
    [ -z "${AMBF_SETUP:-}" ] || { [ -f "$AMBF_SETUP" ] && source_quietly "$AMBF_SETUP"; } || warn "AMBF_SETUP $AMBF_SETUP not found"
    export ROS_MASTER_URI=${ROS_MASTER_URI:-http://127.0.0.1:11311}
    hostport=${ROS_MASTER_URI#*://}
    hostport=${hostport%%/*}
    master_host=${hostport%:*}
    master_port=${hostport##*:}
    export ROS_HOME=${ROS_HOME:-$RUN/ros}
    if timeout 3 bash -c 'exec 3<>"/dev/tcp/$1/$2"' _ "$master_host" "$master_port" 2>/dev/null; then
        log "ROS master at $ROS_MASTER_URI"
        have_ros=1
    elif command -v rosmaster >/dev/null 2>&1 && [[ $master_host =~ ^(127\.0\.0\.1|localhost)$ ]]; then
        export ROS_IP=${ROS_IP:-127.0.0.1}
        start rosmaster 1 rosmaster --core -p "$master_port"
        wait_for "rosmaster on port $master_port" 15 "${PIDS[-1]}" listening "$master_port"
        have_ros=1
    else
        warn "no ROS master at $ROS_MASTER_URI and none can be started here (rosmaster not found or the URI is not local): no plugin, the status view shows the preview"
        have_ros=0
        status_args+=(--no-ros)
    fi
    if [ "$have_ros" = 1 ]; then
        if [ "$USE_AMBF" = 1 ] && command -v "$AMBF_SIMULATOR" >/dev/null 2>&1; then
            read -r -a ambf_extra <<<"${AMBF_ARGS:-}"
            start ambf 1 "$AMBF_SIMULATOR" --launch_file "$AMBF_LAUNCH" -l "$AMBF_LOAD" "${ambf_extra[@]}"
            log "AMBF: $AMBF_SIMULATOR --launch_file $AMBF_LAUNCH -l $AMBF_LOAD ${AMBF_ARGS:-}"
        else
            log "AMBF: not started ($([ "$USE_AMBF" = 1 ] && echo "$AMBF_SIMULATOR not found" || echo "--no-ambf")); the plugin runs without it"
        fi
        start plugin 1 "$PY" -m ambf_plugin.node --config "$SCENE"
        mkdir -p "$RUN/poses"
        tum=() topics=()
        while read -r path topic; do tum+=("$path") topics+=("$topic"); done \
            < <("$PY" "$REPO/launch_config/adf/make_sample_poses.py" --scene "$SCENE" --out "$RUN/poses")
        if [ ${#tum[@]} -gt 0 ]; then
            start replay 0 "$PY" -m pipelines.cli replay "${tum[@]}" --topic "${topics[@]}" --loop \
                --rate "$REPLAY_RATE" --wait-subscribers 1
            log "replay: ${topics[*]} (synthetic poses, looping)"
        else
            warn "no sample poses for $SCENE: nothing is replayed"
        fi
    fi
fi

if [ "$STATUS_VIEW" = 1 ]; then
    start status_view 0 "$PY" -m ambf_plugin.status_view "${status_args[@]}"
fi

# ----------------------------------------------------------------------------- running
host_shown=$NOVNC_LISTEN
[ "$host_shown" != 0.0.0.0 ] || host_shown=127.0.0.1
log "display :$DISPLAY_NUM (${GEOMETRY}x$DEPTH), VNC on 127.0.0.1:$VNC_PORT, noVNC on $NOVNC_LISTEN:$NOVNC_PORT, logs in $LOG_DIR"
log "open http://$host_shown:$NOVNC_PORT/vnc.html?autoconnect=true&resize=scale in a browser (in docker: the host port that compose maps to $NOVNC_PORT)"
log "ready"

while :; do
    for i in "${!PIDS[@]}"; do
        if [ "${ENDED[i]}" = 1 ] || alive "${PIDS[i]}"; then continue; fi
        ENDED[i]=1
        rc=0
        wait "${PIDS[i]}" 2>/dev/null || rc=$?
        if [ "${CRITICAL[i]}" = 1 ]; then
            warn "${NAMES[i]} ended (exit status $rc): stopping everything"
            show_log "${NAMES[i]}" "${LOGS[i]}"
            exit 1
        fi
        log "${NAMES[i]} ended (exit status $rc); log: ${LOGS[i]}"
    done
    sleep 0.5 &
    TICK_PID=$!
    wait "$TICK_PID" 2>/dev/null || true
done
