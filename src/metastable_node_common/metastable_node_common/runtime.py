"""The life of a metastable node process: arguments, signals, executor, spin loop, shutdown.

Facts of rclpy 7.1 from pip on this machine that shape it (see docs/ros.md):
- ``EventsExecutor.spin()`` does not dispatch here, so both executors are driven by ``spin_once``;
- a SIGINT delivered as KeyboardInterrupt inside EventsExecutor code aborts the process, so
  Python-level handlers that only take note are installed *before* ``rclpy.init`` (rclpy's own
  handlers then chain to them and shut the context down), and installed again after
  ``rclpy.try_shutdown`` (which restores the default disposition) so that a late second signal
  cannot kill a node that is already stopping.
"""

from __future__ import annotations

import argparse
import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.utilities import remove_ros_args

_STOP: list = []


def _on_signal(signum, _frame):
    _STOP.append(signum)


def install_signal_handlers() -> None:
    """SIGINT/SIGTERM handlers that only take note (see the module docstring)."""
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)


def stop_requested() -> bool:
    return bool(_STOP)


def make_executor(kind: str):
    """``"events"``: rclpy.experimental.EventsExecutor (lowest latency); ``"single"``: SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise ValueError(f"unknown executor {kind!r}")


def spin(ex) -> None:
    """Spin until SIGINT/SIGTERM or until the context shuts down."""
    while rclpy.ok() and not _STOP:
        ex.spin_once(timeout_sec=0.1)


def _parse_args(prog: str, description: str, argv):
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--executor", choices=("events", "single"), default="events",
                    help="rclpy executor: EventsExecutor (default, lowest latency) or SingleThreadedExecutor")
    return ap.parse_args(argv)


def run_node(prog: str, description: str, node_factory, args=None, config_errors: tuple = (ValueError,)) -> int:
    """Run one node to completion and return the process exit code.

    0: stopped by SIGINT/SIGTERM or finished (a node may end itself with ``SystemExit(code)``);
    2: malformed arguments, or ``node_factory`` raised one of ``config_errors`` (bad parameters,
    nothing to run), reported in one line. Other errors propagate (a bug), except while the
    context is already shutting down during start-up.
    """
    argv = sys.argv if args is None else args
    try:
        opts = _parse_args(prog, description, remove_ros_args(argv)[1:])
        install_signal_handlers()
        rclpy.init(args=argv)
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args: say so, no traceback
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    node = None
    rc = 0
    try:
        node = node_factory()
        from .provenance import write_trust_file
        write_trust_file(node)  # $METASTABLE_TRUST_DIR: the runner learns this node's publisher GIDs
        ex = make_executor(opts.executor)
        ex.add_node(node)
        spin(ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        rc = int(exc.code or 0)
    except config_errors as exc:
        if rclpy.ok():
            print(f"{prog}: {exc}", file=sys.stderr)
            rc = 2
    except Exception as exc:  # noqa: BLE001
        if rclpy.ok():
            raise
        print(f"{prog}: stopped during start-up ({type(exc).__name__})", file=sys.stderr)  # SIGINT/SIGTERM
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        install_signal_handlers()
    return rc
