"""Sub-commands on walk recordings: inspect (read back, CSV, plot) and replay (back onto ROS)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys

from metastable.cli._common import EXIT_BAD_INPUT, OneLineParser, run_command
from metastable.io.recording import (STEP_TABLE_TOPICS, RecordingError, format_table, plot_table, read_recording,
                                     recover_recording, step_table, summary, write_csv)
from metastable.io.safeio import PathError, check_output_file, os_error_line


def inspect_command(argv) -> int:
    """``metastable inspect RECORDING ...``: the recording reader, with its own parser and --help."""
    return run_command("metastable inspect", inspect_main, argv)


def inspect_main(argv=None) -> int:
    """Run ``metastable inspect RECORDING [--plot PNG] [--csv FILE] [--limit N] [--json] [--recover]``.

    Returns
    -------
    int
        0 read completely; 1 data was lost (damaged regions); 2 bad arguments or not a recording.
    """
    ap = OneLineParser(prog="metastable inspect",
                                 description="Print the per-step table of a walk recording (and plot it).")
    ap.add_argument("recording", help="bag directory (metadata.yaml + .mcap), .mcap file, or a metastable-walk run folder")
    ap.add_argument("--plot", metavar="PNG", help="render joint angles, slope and controller over steps")
    ap.add_argument("--limit", type=int, default=40, help="rows shown (first and last half; default 40)")
    ap.add_argument("--all", action="store_true", help="show every row")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON instead of the table")
    ap.add_argument("--csv", metavar="FILE", help="write the per-step table as CSV (columns: metastable.io.recording.CSV_COLUMNS)")
    ap.add_argument("--recover", metavar="OUT", nargs="?", const="",
                    help="rewrite an incomplete recording as a complete bag (default <recording>-recovered)")
    a = ap.parse_args(argv)

    try:
        if a.plot:
            check_output_file(a.plot, "--plot")
        if a.csv:
            check_output_file(a.csv, "--csv")
        if a.recover is not None:
            dst = recover_recording(a.recording, a.recover or None)
            print(f"recovered bag written to {dst}")
        raw = read_recording(a.recording, STEP_TABLE_TOPICS)
        tab = step_table(raw)
    except (RecordingError, PathError) as exc:
        print(f"metastable inspect: {exc}", file=sys.stderr)
        return 2
    s = summary(tab)
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        print(format_table(tab, None if a.all else a.limit))
        print()
        if not tab.complete and not raw.damage:
            print("note: the recording is incomplete (recorder stopped without closing it); "
                  "every complete chunk was read. Use --recover to rewrite it.")
        print(" ".join(f"{k}={v}" for k, v in s.items() if k not in ("missing",)))
    if a.plot:
        print(f"plot written to {plot_table(tab, a.plot)}")
    if a.csv:
        try:
            print(f"{len(tab)} rows written to {write_csv(tab, a.csv)}")
        except OSError as exc:
            print(f"metastable inspect: cannot write --csv: {os_error_line(exc, a.csv)}", file=sys.stderr)
            return 2
    if raw.damage:  # data was lost: say where, and fail
        print(f"metastable inspect: damaged recording: {'; '.join(raw.damage)}", file=sys.stderr)
        return 1
    return 0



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
