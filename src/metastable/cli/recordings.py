"""Sub-commands on walk recordings: inspect (read back, CSV, plot) and replay (back onto ROS)."""

from __future__ import annotations

import argparse
import importlib.util
import sys

from metastable.cli._common import EXIT_BAD_INPUT, run_command


def inspect_command(argv) -> int:
    """``metastable inspect RECORDING ...``: the recording reader, with its own parser and --help."""
    from metastable.recording import inspect_main

    return run_command("metastable inspect", inspect_main, argv)


def replay_command(argv) -> int:
    """``metastable replay RECORDING ...``: republish a recording onto live ROS topics.

    Replay publishes to ROS, so it lives in the node stack (``metastable_launch.replay``); when
    that is not installed the command says so (exit status 2) instead of failing on an import.
    """
    if importlib.util.find_spec("metastable_launch") is None:
        print("metastable replay: error: the ROS node stack (metastable_launch) is not installed; "
              "run scripts/setup.sh", file=sys.stderr)
        return EXIT_BAD_INPUT
    from metastable_launch.replay import main as replay_main

    return run_command("metastable replay", replay_main, argv)


def register(sub) -> None:
    """Add inspect and replay to the sub-command parsers ``sub`` (for --help; they parse their own)."""
    p = sub.add_parser("inspect", help="read a walk recording (MCAP / rosbag2 folder / run folder) back",
                       description="Per-step table (step, state, slope, choice, fall) of a recorded walk; "
                       "--plot FILE renders joint angles, slope and controller over steps. All options: "
                       "metastable inspect RECORDING --help.", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="RECORDING [--plot out.png] [--json] [--all] [--limit N]")
    p.set_defaults(func=lambda a: inspect_command(a.args))

    p = sub.add_parser("replay", help="publish a walk recording back onto live ROS topics (with /clock)",
                       description="metastable replay RECORDING [--rate R]: every recorded message, paced by "
                       "sim time. All options: metastable replay RECORDING --help.", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="RECORDING [--rate R] [--namespace NS] ...")
    p.set_defaults(func=lambda a: replay_command(a.args))
