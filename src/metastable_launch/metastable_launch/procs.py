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
Child-process management: no orphans, ordered stops.

Children are started with ``PR_SET_PDEATHSIG`` (Linux ``prctl``): the kernel sends them a signal
when the thread that forked them dies, even if the runner is SIGKILLed. SIGTERM is used so that
nodes shut down cleanly (and the recorder closes its MCAP file) rather than dying mid-write.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
import time

PR_SET_PDEATHSIG = 1
_libc = None


def _prctl():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc.prctl


def pdeathsig_preexec(sig: int = signal.SIGTERM, nice: int = 0, cpus=None):
    """
    Return a ``preexec_fn`` for Popen: deliver ``sig`` to the child when its parent dies.

    Also exits at once if the parent already died between fork and exec (the race prctl leaves).
    ``nice`` > 0 lowers the child's CPU priority (for work off the critical path, e.g. recording).
    ``cpus`` (a set of CPU numbers) pins the child before it execs, so every thread it starts
    later (DDS, numba) inherits the set.
    """
    parent = os.getpid()
    prctl = _prctl()  # resolve before fork: no dlopen in the child

    def preexec():
        if prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            os._exit(121)
        if os.getppid() != parent:
            os._exit(122)
        if nice > 0:
            os.nice(nice)
        if cpus:
            os.sched_setaffinity(0, cpus)

    return preexec


def cpu_plan(available=None):
    """
    Return (simulator CPUs, everyone else's CPUs) for ``metastable-walk --pin-cpus``, or None.

    The simulator gets the first CPU this process may run on, to itself; the policy, the
    terrain, the recorder and the runner share the others. None with fewer than two CPUs.
    """
    cpus = sorted(os.sched_getaffinity(0) if available is None else available)
    if len(cpus) < 2:
        return None
    return frozenset(cpus[:1]), frozenset(cpus[1:])


def pin_this_process(cpus) -> None:
    """Pin every thread of this process (rclpy's and the DDS library's included) to ``cpus``."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except (ProcessLookupError, ValueError):  # a thread that has just ended
            pass


def script_path(name: str) -> str:
    """Path of a console script of this environment (next to the interpreter), else ``name``."""
    import shutil
    import sys
    from pathlib import Path

    if os.sep in name:
        return name
    cand = Path(sys.executable).parent / name
    if cand.is_file() and os.access(cand, os.X_OK):
        return str(cand)
    return shutil.which(name) or name


def stop_process(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 10.0) -> int | None:
    """
    Stop a process: signal it, wait, escalate; return its exit code.

    Signal ``proc`` (``sig=None``: it was signalled already) and wait; escalate to SIGTERM, then
    (after :func:`dump_stacks`, so that its log says where it hung) SIGKILL. Returns its exit
    code. A second SIGINT is never sent: a process that has finished its rclpy shutdown has the
    default disposition again and would die of it.
    """
    if proc.poll() is not None:
        return proc.returncode
    for s, t in ((sig, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        try:
            if s == signal.SIGKILL:
                dump_stacks(proc)
            if s is not None:
                proc.send_signal(s)
        except ProcessLookupError:
            break
        try:
            proc.wait(t)
            break
        except subprocess.TimeoutExpired:
            continue
    return proc.returncode


STACK_DUMP_WAIT_S = 0.5


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (its SigCgt mask in /proc)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (int(sig) - 1) & 1)
    except (OSError, ValueError, IndexError):
        pass
    return False


def dump_stacks(proc: subprocess.Popen, wait_s: float = STACK_DUMP_WAIT_S) -> None:
    """
    Ask a process that would not stop to write its threads' stacks to its log, before a SIGKILL.

    Our nodes and the recorder dump every thread's Python stack to stderr on
    ``metastable_node_common.runtime.STACK_DUMP_SIGNAL`` (faulthandler). It is sent only to a
    process that catches it (``SigCgt`` of /proc/<pid>/status), so that one which has not
    installed the dump (still importing, or not ours) is not killed by the signal's default
    action and keeps its SIGKILL exit code.
    """
    from metastable_node_common.runtime import STACK_DUMP_SIGNAL

    if proc.poll() is not None or not _catches(proc.pid, STACK_DUMP_SIGNAL):
        return
    try:
        proc.send_signal(STACK_DUMP_SIGNAL)
    except ProcessLookupError:
        return
    try:
        proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        pass


def wait_any_exit(procs, timeout: float) -> subprocess.Popen | None:
    """Return the first of ``procs`` that has exited within ``timeout`` s, or None."""
    end = time.monotonic() + timeout
    while True:
        for p in procs:
            if p.poll() is not None:
                return p
        if time.monotonic() >= end:
            return None
        time.sleep(0.02)
