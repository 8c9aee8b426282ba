# Copyright 2026 metastable developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Helpers for tests that start real nodes: a private ROS graph per test, child processes, waits.

Every graph gets its own ROS_DOMAIN_ID (derived from the pid and a counter; or
``$METASTABLE_TEST_DOMAIN_ID`` for every graph and run of the session, on a machine where one
domain is set aside for it: the tests run one after another), host-only DDS
(metastable_launch.dds) and a temporary ROS_LOG_DIR; /dev/shm files its processes leave are
removed at the end. Import the fixture in a conftest.py:
``from metastable_launch.testing import ros_graph``.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from . import dds
from .procs import pdeathsig_preexec, script_path

_counter = itertools.count()
TEST_DOMAIN_ENV = 'METASTABLE_TEST_DOMAIN_ID'


def graph_domain_id(offset: int) -> int:
    """Return a test graph's or run's domain: $METASTABLE_TEST_DOMAIN_ID, else from the pid."""
    pinned = os.environ.get(TEST_DOMAIN_ENV)
    if pinned:
        return dds.validate_domain_id(pinned)
    return dds.domain_id_for(os.getpid(), offset=offset)


class RosGraph:
    """A test's private graph: a node in the test process plus child processes on its domain."""

    def __init__(self, domain_id: int, log_dir: str):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.domain_id = domain_id
        self.log_dir = log_dir
        self.env = dds.dds_env(domain_id, log_dir)
        dds.apply_dds_env(domain_id, log_dir)  # for this process's own participant
        self.context = Context()
        rclpy.init(
            context=self.context,
            domain_id=domain_id,
            signal_handler_options=rclpy.signals.SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node(f"test_probe_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.procs: list[subprocess.Popen] = []
        self._logs: list[Path] = []

    # -- processes ---------------------------------------------------------------------------
    def start(self, args, name: str | None = None, env: dict | None = None) -> subprocess.Popen:
        """Start a child (output to a log file); it is killed with the test process (PDEATHSIG)."""
        name = name or Path(str(args[0])).name
        log = Path(self.log_dir) / f"{name}-{len(self.procs)}.log"
        fh = open(log, "wb")
        args = [script_path(str(args[0]))] + [str(a) for a in args[1:]]
        p = subprocess.Popen(
            args,
            env=env or self.env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=pdeathsig_preexec(signal.SIGTERM),
            cwd=self.log_dir,
        )
        fh.close()
        p.log_path = log
        self.procs.append(p)
        self._logs.append(log)
        return p

    def start_module(self, module: str, *args, name: str | None = None, env: dict | None = None):
        return self.start(
            [sys.executable, "-m", module, *args], name=name or module.split(".")[0], env=env
        )

    @staticmethod
    def output(proc) -> str:
        try:
            return Path(proc.log_path).read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, proc, sig=signal.SIGINT, timeout: float = 15.0) -> int:
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        return proc.returncode

    # -- graph -------------------------------------------------------------------------------
    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def spin_until(self, cond, timeout: float = 20.0, what: str = "condition") -> None:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        import rclpy

        for p in self.procs:
            if p.poll() is None:
                self.stop(p, signal.SIGINT, timeout=10)
        try:
            self.executor.shutdown()
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="session")
def _session_shm_janitor():
    """At the end of the session remove the /dev/shm files the session's processes left behind."""
    janitor = dds.ShmJanitor()
    yield janitor
    janitor.clean(exiting=True)


@pytest.fixture
def ros_graph(_session_shm_janitor):
    """Give one test a private ROS graph (own domain id, host-only DDS, temporary log dir)."""
    janitor = dds.ShmJanitor()
    domain = graph_domain_id(7 * next(_counter))
    with tempfile.TemporaryDirectory(prefix="metastable-rostest-") as log_dir:
        g = RosGraph(domain, log_dir)
        try:
            yield g
        finally:
            g.close()
            janitor.clean()
