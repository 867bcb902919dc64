"""A real ROS 1 master for integration tests: ``rosmaster --core`` on a free port, with a
private ROS_HOME, and the environment a child process needs to reach it."""

import os
import socket
import subprocess
import time
from contextlib import contextmanager


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ros_env(port, ros_home):
    """os.environ plus ROS_MASTER_URI / ROS_IP / ROS_HOME for a master on ``port``."""
    env = dict(os.environ)
    env.update(ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               ROS_HOME=str(ros_home), PYTHONUNBUFFERED="1")
    env.pop("ROS_NAMESPACE", None)
    return env


def wait_for_master(uri, timeout=10.0):
    """Block until the master at ``uri`` answers getPid; returns its pid."""
    import xmlrpc.client
    deadline = time.monotonic() + timeout
    while True:
        try:
            code, _, pid = xmlrpc.client.ServerProxy(uri).getPid("/test")
            if code == 1:
                return pid
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"no ROS master at {uri} after {timeout} s")
        time.sleep(0.02)


class Master:
    """A running rosmaster: ``env`` for child processes, ``uri``, ``stop()`` and ``start()``
    (the same port, so a restart looks to nodes like the master coming back)."""

    def __init__(self, ros_home, port=None):
        self.port = port or free_port()
        self.env = ros_env(self.port, ros_home)
        self.uri = self.env["ROS_MASTER_URI"]
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen(["rosmaster", "--core", "-p", str(self.port)], env=self.env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for_master(self.uri)
        return self

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@contextmanager
def running_master(ros_home):
    m = Master(ros_home).start()
    try:
        yield m
    finally:
        m.stop()
