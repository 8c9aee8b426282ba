"""metastable: switching policies for metastable walking of a five-link planar biped.

The library knows nothing of ROS. Angles inside are radians; degrees appear only at the
user-facing edges (command line, files meant for people), as in the paper.
"""

__version__ = "0.1.0"


_NUMBA_CACHE_DIR = ""
"""numba's cache folder this package chose at import (:func:`_configure_numba_cache`)."""


def _configure_numba_cache() -> None:
    """Point numba's on-disk cache at a folder keyed by the hash of this package's sources.

    Numba invalidates a cached kernel only when the file that defines it changes, not when a
    function it calls (or inlines) from another module does; keying the cache folder on every
    source file of the package makes a stale kernel impossible. ``NUMBA_CACHE_DIR`` sets the root.
    """
    import hashlib
    import os
    import pathlib

    here = pathlib.Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(here.rglob("*.py")):  # every module of every subpackage
        digest.update(path.relative_to(here).as_posix().encode())
        digest.update(path.read_bytes())
    import sys

    # the root the first process of a run chose; its children (nodes, workers) inherit it, so that
    # NUMBA_CACHE_DIR set below is not taken for a root once more
    root = (os.environ.get("METASTABLE_NUMBA_CACHE_ROOT") or os.environ.get("NUMBA_CACHE_DIR")
            or os.path.join(os.environ.get("XDG_CACHE_HOME")
                            or os.path.join(os.path.expanduser("~"), ".cache"), "metastable-numba"))
    path = os.path.join(root, digest.hexdigest()[:16])
    global _NUMBA_CACHE_DIR
    _NUMBA_CACHE_DIR = path
    os.environ["METASTABLE_NUMBA_CACHE_ROOT"] = root
    if "numba" in sys.modules:
        sys.modules["numba"].config.CACHE_DIR = path
    else:  # numba reads it when (and only if) it is imported: no numba import here (~0.5 s)
        os.environ["NUMBA_CACHE_DIR"] = path


def walk_kernels_marker() -> str:
    """Path of the file ``metastable precompile`` leaves once the walk's kernels are compiled.

    In the cache folder of this source hash (set at import), and named by this installation's
    folder too: numba keeps each checkout's kernels apart (its cache index is keyed by the
    source file's path), so a second clone of the same sources compiles its own.
    """
    import hashlib
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    tag = hashlib.sha256(here.encode()).hexdigest()[:12]
    return os.path.join(_NUMBA_CACHE_DIR, f"walk-kernels-{tag}.ok")


def _configure_openmp() -> None:
    """Let idle OpenMP threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``), unless set.

    numba's parallel kernels (value and policy iteration, the MFPT power iterations) run on the
    OpenMP threading layer, whose threads by default spin between parallel regions. On a machine
    whose cores are shared with other jobs a spinning thread holds a core the other thread of the
    same region waits for, and every one of the thousands of short regions of a solve pays a
    scheduler time slice: measured on this 2-core machine at load 8-9, one optimal policy on the
    791-state mesh took 0.7-3 s on two threads against 0.14 s on one; with passive waiting two
    threads took 0.06 s (benchmarks/bench_policies.py, docs/reproduction.md "Performance").
    Results do not depend on the thread count or the wait policy (the reductions have a fixed
    order). libgomp reads the variable when it is loaded, i.e. at the first parallel kernel, so
    setting it here, at import, is in time; an explicit ``OMP_WAIT_POLICY`` in the environment wins.
    """
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


_configure_numba_cache()
_configure_openmp()

from metastable import _compat  # noqa: E402 - after the cache is configured

_compat.install()
