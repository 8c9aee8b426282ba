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
The life of a metastable node process: arguments, signals, executor, spin loop, shutdown.

Facts of rclpy 7.1 from pip on this machine that shape it (see docs/ros.md):

- ``EventsExecutor.spin()`` does not dispatch here, so both executors are driven by
  ``spin_once`` with a short timeout;
- rclpy's own SIGINT handler shuts the context down at once, in the middle of whatever callback
  runs: a publish in that callback then fails with "publisher's context is invalid" (logged as
  FATAL by the executor), and a KeyboardInterrupt raised inside EventsExecutor code aborts the
  process. So rclpy is initialised *without* its signal handlers; Python handlers that only
  take note are installed instead, the spin loop ends at the next ``spin_once`` (within 0.1 s),
  and only then is the node destroyed and the context shut down. Nothing is ever published
  into a dead context;
- while the node is being made (``node_factory``: a gait search, numba kernels compiling on a
  cold cache, tens of seconds) a signal stops the start-up at once instead of waiting for it:
  the handler raises there, and only there (no executor exists yet).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

_STOP: list = []
_STARTING = [False]
SPIN_TIMEOUT_S = 0.1


class StopDuringStartup(Exception):
    """SIGINT/SIGTERM arrived while the node was being made."""


def _on_signal(signum, _frame):
    _STOP.append(signum)
    if _STARTING[0]:
        _STARTING[0] = False
        raise StopDuringStartup(signum)


def install_signal_handlers() -> None:
    """Install SIGINT/SIGTERM handlers that only take note (see the module docstring)."""
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    install_stack_dump()


STACK_DUMP_SIGNAL = signal.SIGUSR1


def install_stack_dump() -> None:
    """
    Have ``STACK_DUMP_SIGNAL`` (SIGUSR1) write every thread's Python stack to stderr.

    By :mod:`faulthandler`, from the C signal handler: it works while the main thread is blocked
    inside rclpy or the DDS library, where no Python handler would run. The runner sends it to a
    process that did not stop when asked, before it kills it, so the process's log says where
    it hung.
    """
    import faulthandler

    faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True, chain=False)


#: Longest a process may take to release its ROS entities once it stops [s]: shorter than the
#: runner waits for a process it asked to stop (10 s), so that a hung teardown is cut short by the
#: process itself, with its own exit code, before the runner would kill it.
TEARDOWN_TIMEOUT_S = 6.0

#: Exit code of a process whose teardown outlasted :data:`TEARDOWN_TIMEOUT_S`: the number of
#: SIGALRM, whose handler is then libc's ``_exit`` (14). The runner reports it as a warning, not as
#: a failed run: the process had done its work when it was asked to stop.
TEARDOWN_TIMEOUT_EXIT_CODE = int(signal.SIGALRM)


@contextlib.contextmanager
def teardown_watchdog(timeout_s: float = TEARDOWN_TIMEOUT_S):
    """
    End the process if the block outlasts ``timeout_s``: stacks on stderr, then exit code 14.

    For the end of a process, after its data is safe: releasing the ROS entities can hang for
    good. A policy node was found at 100 % CPU inside ``rcl_node_fini`` -> Fast DDS
    ``DomainParticipant::set_listener`` (a busy wait for a listener callback;
    eProsima/Fast-DDS#6513 describes that wait), holding the GIL: once with its runner SIGKILLed
    and no one left to kill it, once until its runner killed it (a failed run). No Python code
    runs in such a process, so both parts act from C: :mod:`faulthandler`'s timer thread writes
    every thread's stack at ``timeout_s``, and 1 s later SIGALRM (an interval timer) reaches
    libc's ``_exit`` installed as its handler, which exits with the signal's number,
    :data:`TEARDOWN_TIMEOUT_EXIT_CODE`.
    """
    import ctypes
    import faulthandler

    libc = ctypes.CDLL(None, use_errno=True)
    libc.signal.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.signal.restype = ctypes.c_void_p
    previous = libc.signal(signal.SIGALRM, ctypes.cast(libc._exit, ctypes.c_void_p))
    faulthandler.dump_traceback_later(timeout_s, exit=False)
    signal.setitimer(signal.ITIMER_REAL, timeout_s + 1.0)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        faulthandler.cancel_dump_traceback_later()
        libc.signal(signal.SIGALRM, previous)


def stop_requested() -> bool:
    """Return whether SIGINT or SIGTERM has arrived."""
    return bool(_STOP)


def make_executor(kind: str):
    """
    Return an executor: ``"events"`` (EventsExecutor, lowest latency) or ``"single"``.

    Raises
    ------
    ValueError
        For any other kind (MultiThreadedExecutor stalls 50-350 ms here: not for the loop).

    """
    if kind == 'events':
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == 'single':
        return SingleThreadedExecutor()
    raise ValueError(f'unknown executor {kind!r}')


def spin(ex, timeout_s: float = SPIN_TIMEOUT_S) -> None:
    """
    Spin ``ex`` until SIGINT/SIGTERM or until the context shuts down.

    Parameters
    ----------
    ex : rclpy executor
        With the node(s) added.
    timeout_s : float
        Longest wait of one ``spin_once`` [s]: how late a signal is noticed at most.

    """
    while rclpy.ok() and not _STOP:
        ex.spin_once(timeout_sec=timeout_s)


EXECUTOR_SHUTDOWN_TIMEOUT_S = 2.0


def close_executor(ex, timeout_s: float = EXECUTOR_SHUTDOWN_TIMEOUT_S) -> None:
    """
    Shut ``ex`` down while its nodes and the context are still alive; call before destroying them.

    rclpy's EventsExecutor shuts itself down in its destructor, leaving the ``with`` of every
    entity it waited on. When that destructor runs only after the node has been destroyed and the
    context shut down (when the function holding the executor returns), it can block there for
    good: a terrain node hung so at the end of 2 of ~33 benchmark walks, inside
    ``EventHandler.__exit__`` (SIGUSR1 stack dump), until the runner killed it.
    """
    if ex is None:
        return
    try:
        ex.shutdown(timeout_sec=timeout_s)
    except Exception:  # noqa: BLE001 - a context already gone: nothing left to release
        pass


def _parse_args(prog: str, description: str, argv):
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument(
        '--executor',
        choices=('events', 'single'),
        default='events',
        help='rclpy executor: EventsExecutor (default, lowest latency) or SingleThreadedExecutor',
    )
    return ap.parse_args(argv)


def run_node(
    prog: str, description: str, node_factory, args=None, config_errors: tuple = (ValueError,)
) -> int:
    """
    Run one node to completion and return the process exit code.

    Parameters
    ----------
    prog : str
        Program name for messages.
    description : str
        One line for ``--help``.
    node_factory : callable
        ``() -> rclpy.node.Node``, called after ``rclpy.init``.
    args : list of str, optional
        Command line (default ``sys.argv``), with ``--ros-args``.
    config_errors : tuple of exception types
        What ``node_factory`` raises for bad parameters.

    Returns
    -------
    int
        0: stopped by SIGINT/SIGTERM or finished (a node may end itself with
        ``SystemExit(code)``); 2: malformed arguments, or ``node_factory`` raised one of
        ``config_errors`` (reported in one line). Other errors propagate (a bug).

    """
    argv = sys.argv if args is None else args
    try:
        opts = _parse_args(prog, description, remove_ros_args(argv)[1:])
        install_signal_handlers()
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args: say so, no traceback
        print(f'{prog}: {exc}', file=sys.stderr)
        return 2
    node = None
    ex = None
    rc = 0
    try:
        from .provenance import write_trust_file

        _STARTING[0] = not _STOP
        if _STOP:
            raise StopDuringStartup(_STOP[0])
        node = node_factory()
        write_trust_file(node)  # $METASTABLE_TRUST_DIR: the runner learns the publisher GIDs
        _STARTING[0] = False
        if not _STOP:
            ex = make_executor(opts.executor)
            ex.add_node(node)
            spin(ex)
    except StopDuringStartup:
        print(f'{prog}: stopped during start-up', file=sys.stderr)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        rc = int(exc.code or 0)
    except config_errors as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        rc = 2
    finally:
        _STARTING[0] = False
        with teardown_watchdog():
            close_executor(ex)
            ex = None
            # the context first, as rclpy's own handler would, but here no callback is running:
            # nothing can publish into it any more (the executor is not spun again)
            rclpy.try_shutdown()
            if node is not None:
                node.destroy_node()
        install_signal_handlers()
    return rc
