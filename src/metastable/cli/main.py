"""The ``metastable`` command: the top-level parser and the dispatch to sub-commands.

Every sub-command has ``--help``. Controllers are named 1 and 2 as in the paper; slopes are in
degrees at this edge and radians inside the library. Bad input exits with status 2 and a one-line
message naming the problem (README.md, "Exit codes").
"""

from __future__ import annotations

import argparse
import sys

from metastable.cli import model, pipeline, recordings
from metastable.cli._common import OneLineParser, run_command


def build_parser() -> argparse.ArgumentParser:
    """The parser of every sub-command (each module of :mod:`metastable.cli` registers its own)."""
    from metastable import __version__

    ap = OneLineParser(prog="metastable", description="Switching policies for metastable walking "
                       "of a five-link biped: step map, gaits, Monte Carlo, meshing, MFPT, policies.")
    ap.add_argument("--version", action="version", version=f"metastable {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in (model, recordings, pipeline):
        module.register(sub)
    return ap


def main(argv=None) -> int:
    """Run ``metastable ARGV...`` and return its exit status (0 ok, 1 failed, 2 bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["inspect"]:  # the recording reader has its own parser (and --help)
        return recordings.inspect_command(argv[1:])
    if argv[:1] == ["replay"]:
        return recordings.replay_command(argv[1:])
    ap = build_parser()
    try:
        a = ap.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a bad argument (already reported in one line)
        return int(exc.code or 0)
    return run_command(f"metastable {a.command}", a.func, a)
