"""``python -m metastable.cli``: the same as the ``metastable`` command."""

from metastable.cli.main import main

raise SystemExit(main())
