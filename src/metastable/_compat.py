"""Old import paths of modules that moved into subpackages, kept so that user code keeps working.

``import metastable.gait`` (the flat layout before version 0.2) returns the module object of
``metastable.dynamics.gait`` itself, not a copy: attributes, ``isinstance`` checks and
monkeypatching behave the same under both names. New code imports the new paths
(docs/ARCHITECTURE.md); this table is the only place that knows the old ones.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

MOVED_MODULES = {
    "metastable.gait": "metastable.dynamics.gait",
    "metastable.reference": "metastable.dynamics.reference",
    "metastable.montecarlo": "metastable.analysis.montecarlo",
    "metastable.mesh": "metastable.analysis.mesh",
    "metastable.validation": "metastable.analysis.validation",
    "metastable.identify": "metastable.analysis.identify",
    "metastable.report": "metastable.analysis.report",
    "metastable.policy_table": "metastable.io.policy_table",
    "metastable.safeio": "metastable.io.safeio",
    "metastable.pipeline_cli": "metastable.cli.pipeline",
    "metastable.recording": "metastable.io.recording",
    "metastable.robot": "metastable.viewer.robot",
    "metastable.scene": "metastable.viewer.scene",
    "metastable.model": "metastable.dynamics.model",
    "metastable.control": "metastable.dynamics.control",
    "metastable.step": "metastable.dynamics.step",
    "metastable.markov": "metastable.analysis.markov",
    "metastable.policies": "metastable.analysis.policies",
    "metastable.transitions": "metastable.analysis.transitions",
}
"""Old module path -> the module's path in the current layout."""


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old module path and loads it as the module at its new path."""

    def __init__(self):
        self._own_specs = {}

    def find_spec(self, fullname, path=None, target=None):
        """A spec for an old module path, None for every other name."""
        if fullname not in MOVED_MODULES:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        """The module at the new path (imported if needed): the same object serves both names."""
        module = importlib.import_module(MOVED_MODULES[spec.name])
        self._own_specs[module.__name__] = module.__spec__
        return module

    def exec_module(self, module):
        """Nothing to run: the module already ran under its new name.

        The import system has just set its ``__spec__`` to the alias's spec: give it back its
        own, so that it still names its file.
        """
        module.__spec__ = self._own_specs.pop(module.__name__)


def install() -> None:
    """Register the old paths with the import system (idempotent)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
