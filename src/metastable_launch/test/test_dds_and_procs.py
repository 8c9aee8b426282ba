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

"""DDS environment, /dev/shm janitor and the no-orphans process start (no ROS graph needed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from metastable_launch import dds, procs


def test_dds_env_keeps_discovery_on_this_host(tmp_path):
    env = dds.dds_env(
        17,
        tmp_path / "log",
        base={"PATH": "/bin", "ROS_STATIC_PEERS": "10.0.0.1", "ROS_DOMAIN_ID": "233"},
    )
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["FASTDDS_BUILTIN_TRANSPORTS"] == "SHM"
    assert env["ROS_DOMAIN_ID"] == "17" and "ROS_STATIC_PEERS" not in env
    assert (tmp_path / "log").is_dir() and env["ROS_LOG_DIR"] == str(tmp_path / "log")
    dds.check_env(env)
    for bad in (
        {**env, "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"},
        {**env, "ROS_DOMAIN_ID": "233"},
        {k: v for k, v in env.items() if k != "ROS_LOG_DIR"},
    ):
        with pytest.raises((RuntimeError, ValueError)):
            dds.check_env(bad)


def test_domain_ids_are_in_range_and_vary_with_the_pid():
    ids = {dds.domain_id_for(p) for p in range(1000, 1100)}
    assert len(ids) == 100 and min(ids) >= 1 and max(ids) <= 100
    for bad in (-1, 102, 233):
        with pytest.raises(ValueError):
            dds.validate_domain_id(bad)


def test_janitor_removes_only_new_unheld_fastdds_files(tmp_path):
    (tmp_path / "fastrtps_old").write_bytes(b"x")
    (tmp_path / "someone_else").write_bytes(b"x")
    j = dds.ShmJanitor(tmp_path)
    for name in (
        "fastrtps_0123abcd",
        "fastrtps_0123abcd_el",
        "sem.fastrtps_port7411_mutex",
        "not_dds",
    ):
        (tmp_path / name).write_bytes(b"x")
    held = tmp_path / "fastrtps_held"
    held.write_bytes(b"x")
    with open(held, "rb"):  # a live process (this one) holds it: it stays
        removed = j.clean()
    assert sorted(removed) == [
        "fastrtps_0123abcd",
        "fastrtps_0123abcd_el",
        "sem.fastrtps_port7411_mutex",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fastrtps_held",
        "fastrtps_old",
        "not_dds",
        "someone_else",
    ]


def test_children_die_with_their_parent(tmp_path):
    """A middle process starts a child with PR_SET_PDEATHSIG, is SIGKILLed: the child goes too."""
    script = tmp_path / "middle.py"
    script.write_text(
        textwrap.dedent(f"""
        import subprocess, sys, signal, time
        sys.path.insert(0, {str(os.path.dirname(os.path.dirname(procs.__file__)))!r})
        from metastable_launch.procs import pdeathsig_preexec
        p = subprocess.Popen(["sleep", "60"], preexec_fn=pdeathsig_preexec(signal.SIGTERM))
        print(p.pid, flush=True)
        time.sleep(60)
    """)
    )
    middle = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(middle.stdout.readline())
    assert os.path.exists(f"/proc/{child}")
    middle.send_signal(signal.SIGKILL)
    middle.wait(10)
    end = time.monotonic() + 10
    while time.monotonic() < end and os.path.exists(f"/proc/{child}"):
        try:  # reaped by init; a zombie counts as gone
            if open(f"/proc/{child}/stat").read().split(")")[-1].split()[0] == "Z":
                break
        except OSError:
            break
        time.sleep(0.05)
    alive = (
        os.path.exists(f"/proc/{child}")
        and open(f"/proc/{child}/stat").read().split(")")[-1].split()[0] != "Z"
    )
    assert not alive, "the grandchild outlived its SIGKILLed parent"


def test_cpu_plan_gives_the_simulator_a_cpu_of_its_own():
    assert procs.cpu_plan({3}) is None
    assert procs.cpu_plan({5, 1}) == ({1}, {5})
    assert procs.cpu_plan(range(4)) == ({0}, {1, 2, 3})


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_pinned_child_and_its_later_threads_run_on_their_cpus():
    sim, _ = procs.cpu_plan()
    code = (
        "import os, threading\n"
        "seen = []\n"
        "t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))\n"
        "t.start(); t.join()\n"
        "print(sorted(os.sched_getaffinity(0)), seen[0])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        preexec_fn=procs.pdeathsig_preexec(signal.SIGTERM, cpus=sim),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert out == f"{sorted(sim)} {sorted(sim)}"


def test_stop_process_escalates(tmp_path):
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)",
        ]
    )
    time.sleep(0.3)
    t0 = time.monotonic()
    assert procs.stop_process(p, signal.SIGINT, timeout=0.5) == -signal.SIGKILL
    assert time.monotonic() - t0 < 10


def test_a_process_that_will_not_stop_writes_its_stacks_before_the_kill(tmp_path):
    """A node hung at shutdown leaves where it hung in its log (faulthandler on SIGUSR1)."""
    log = tmp_path / "node.log"
    with open(log, "wb") as fh:
        p = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "import signal, sys, time\n"
                "from metastable_node_common import runtime\n"
                "runtime.install_stack_dump()\n"
                "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "print('ready', flush=True)\n"
                "def stuck_in_shutdown():\n"
                "    time.sleep(60)\n"
                "stuck_in_shutdown()\n",
            ],
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 30
    while b"ready" not in log.read_bytes() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert procs.stop_process(p, signal.SIGINT, timeout=0.5) == -signal.SIGKILL
    text = log.read_text()
    assert "stuck_in_shutdown" in text and "most recent call first" in text


def test_a_hung_teardown_is_a_warning_and_any_other_code_a_failure(tmp_path):
    from metastable_launch import runner
    from metastable_node_common import runtime

    codes = {
        'biped_sim_node': 0,
        'switching_policy_node': runtime.TEARDOWN_TIMEOUT_EXIT_CODE,
        'terrain_node': -9,
        'in_process': None,
    }
    verdicts = runner.stop_verdicts(codes, tmp_path)
    assert [failed for failed, _ in verdicts] == [False, True]
    hung = 'switching_policy_node had stopped, but releasing its ROS entities hung'
    assert hung in verdicts[0][1]
    assert str(tmp_path / 'switching_policy_node.log') in verdicts[0][1]
    assert verdicts[1][1].startswith('metastable-walk: terrain_node exited with code -9')
