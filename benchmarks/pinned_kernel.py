"""The step-map kernel of a pinned git revision, importable beside the current one.

The benchmark compares today's kernel with the one before the restructuring (issue E part 2 and
issue I), and the bit-identity reference (tests/data/step_reference.npz) was generated from that
revision. Rather than keeping a copy of the old kernel in the library, this helper writes the
revision's ``config.py``, ``model.py``, ``control.py`` and ``step.py`` (the whole dependency
closure of the step map) into a package of their own, ``metastable_pinned_<rev>``, and imports it.
Its numba cache lives in the same stable folder, so only the first use compiles.

Usage::

    from pinned_kernel import load_pinned
    old = load_pinned("1a808d5")
    cfg = old.config.ModelConfig()          # the pinned revision's own config class
    old.step.step_batch(X, S, C, cfg)
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import tempfile
import types
from pathlib import Path

PINNED_REVISION = "1a808d5"
"""The last revision with the monolithic ``step_core`` (before issue E part 2 / issue I)."""

_MODULES = ("config", "model", "control", "step")
_REPO = Path(__file__).resolve().parents[1]


def load_pinned(rev: str = PINNED_REVISION, repo: Path | str = _REPO) -> types.SimpleNamespace:
    """Import the step map of git revision ``rev`` of ``repo`` as a separate package.

    Returns a namespace with the modules ``config``, ``model``, ``control`` and ``step`` of that
    revision. Raises RuntimeError when git or the revision is not available.
    """
    name = f"metastable_pinned_{rev}"
    if name in sys.modules:
        pkg = sys.modules[name]
        return types.SimpleNamespace(**{m: importlib.import_module(f"{name}.{m}") for m in _MODULES}, package=pkg)
    root = Path(os.environ.get("METASTABLE_PINNED_DIR") or Path(tempfile.gettempdir()) / "metastable-pinned")
    pkg_dir = root / name
    pkg_dir.mkdir(parents=True, exist_ok=True)
    for m in _MODULES:
        try:
            src = subprocess.run(["git", "-C", str(repo), "show", f"{rev}:src/metastable/{m}.py"], check=True,
                                 capture_output=True).stdout
        except (OSError, subprocess.CalledProcessError) as e:
            raise RuntimeError(f"cannot read src/metastable/{m}.py at revision {rev} with git: {e}") from None
        path = pkg_dir / f"{m}.py"
        if not path.exists() or path.read_bytes() != src:
            path.write_bytes(src)
    init = pkg_dir / "__init__.py"
    if not init.exists():
        init.write_text(f'"""Step map of metastable at git revision {rev} (benchmarks/pinned_kernel.py)."""\n')
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import numba

    # numba's cache for the pinned modules: a folder of its own, stable across runs
    saved = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(root / "numba-cache" / rev)
    try:
        mods = {m: importlib.import_module(f"{name}.{m}") for m in _MODULES}
    finally:
        numba.config.CACHE_DIR = saved
    return types.SimpleNamespace(**mods, package=sys.modules[name])


def pinned_config(pinned: types.SimpleNamespace, config):
    """The pinned revision's ModelConfig with the same fields as ``config`` (a current ModelConfig)."""
    import dataclasses

    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return pinned.config.ModelConfig(**fields)
