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

"""run_node without a ROS graph: argument errors and configuration errors exit 2 in one line."""

import os
import subprocess
import sys
import tempfile

import pytest

CODE = """
import sys
from metastable_node_common.runtime import run_node
def factory():
    raise ValueError("parameter seed must be >= 0")
sys.exit(run_node("demo_node", "demo", factory, sys.argv))
"""


def _env():
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "SHM")
    env.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 5))
    env["ROS_LOG_DIR"] = tempfile.mkdtemp()
    return env


@pytest.mark.parametrize(
    "extra,msg", [([], "parameter seed must be >= 0"), (["--executor", "bogus"], "invalid choice")]
)
def test_run_node_exits_2_with_one_line(extra, msg):
    p = subprocess.run(
        [sys.executable, "-c", CODE, *extra],
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(),
    )
    assert p.returncode == 2 and msg in p.stderr


def test_make_executor_rejects_unknown_kind():
    from metastable_node_common.runtime import make_executor

    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("multi")


SLOW = """
import sys, time
from metastable_node_common.runtime import run_node
def factory():
    print("starting", flush=True)
    t = time.monotonic()
    while time.monotonic() - t < 60:  # a long start-up (a cold numba cache): Python keeps running
        sum(range(1000))
    raise AssertionError("not interrupted")
sys.exit(run_node("demo_node", "demo", factory, sys.argv))
"""


def test_a_signal_during_start_up_stops_the_node_at_once():
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-c", SLOW], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=_env())
    assert p.stdout.readline().strip() == "starting"
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0 and "stopped during start-up" in err, err
    assert time.monotonic() - t0 < 5


STUCK = """
import re, sys, time
from metastable_node_common import runtime
with runtime.teardown_watchdog(float(sys.argv[1])):
    if sys.argv[2] == "stuck":
        # a C call that holds the GIL for minutes, as rcl_node_fini did in Fast DDS's busy wait
        re.match(r"(a+)+$", "a" * 64 + "b")
print("released", flush=True)
time.sleep(2.5 * float(sys.argv[1]))  # past both timers: a watchdog left armed would fire now
"""


@pytest.mark.parametrize("what", ["stuck", "quick"])
def test_a_teardown_that_hangs_holding_the_gil_ends_the_process(what):
    import time

    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", STUCK, "1.0", what], capture_output=True,
                       text=True, timeout=60, env=_env())
    if what == "stuck":  # the stacks at 1 s, the exit 1 s later, with its own code
        from metastable_node_common.runtime import TEARDOWN_TIMEOUT_EXIT_CODE

        assert p.returncode == TEARDOWN_TIMEOUT_EXIT_CODE == 14 and "released" not in p.stdout
        assert "Timeout (0:00:01)!" in p.stderr and "<module>" in p.stderr, p.stderr
        assert time.monotonic() - t0 < 30
    else:  # a teardown within the time: the watchdog is cancelled and never fires
        assert p.returncode == 0 and p.stdout.strip() == "released" and p.stderr == ""
