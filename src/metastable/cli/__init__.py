"""The ``metastable`` command line, one module per group of sub-commands.

- :mod:`metastable.cli.main` -- the top-level parser and :func:`main` (the console script);
- :mod:`metastable.cli.model` -- ``step``, ``gait``, ``walk``, ``identify`` (the model itself);
- :mod:`metastable.cli.pipeline` -- ``mesh``, ``mfpt``, ``policy``, ``export``, ``report``,
  ``validate`` (the offline pipeline of the paper's Sections IV-V);
- :mod:`metastable.cli.recordings` -- ``inspect`` and ``replay`` (walk recordings);
- :mod:`metastable.cli._common` -- the error contract and argument types they share.

The names below are re-exported for code that imported them from ``metastable.cli``.
"""

from metastable.cli._common import (EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, CliError, OneLineParser,
                                    integer_arg, number_arg, parse_number, run_command)
from metastable.cli.main import build_parser, main
from metastable.io.jsonio import jsonable

__all__ = ["main", "build_parser", "run_command", "CliError", "OneLineParser", "parse_number", "number_arg",
           "integer_arg", "jsonable", "EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT"]
