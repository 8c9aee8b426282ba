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
The run's launch description, read from ``launch/walk.launch.yaml``.

The YAML launch file is written for ``ros2 launch`` (the ROS 2 YAML launch format) and is the one
description of which processes a walk has; ``metastable-walk`` reads it here instead of keeping
its own list. Only what a runner needs is interpreted: each node's package, executable, name,
arguments, whether it takes the parameters file, and its remappings, with ``$(var NAME)``
substituted from the runner's values (the file's argument defaults, such as
``$(find-pkg-share ...)``, are for ``ros2 launch`` only).
"""

from __future__ import annotations

import dataclasses
from importlib import metadata
from pathlib import Path
import re
import shlex

LAUNCH_FILE = Path(__file__).resolve().parent / 'launch' / 'walk.launch.yaml'
_VAR = re.compile(r'\$\(var ([A-Za-z_][A-Za-z0-9_]*)\)')


def substitute(text: str, values: dict) -> str:
    """
    Replace every ``$(var NAME)`` in ``text`` by ``values[NAME]``.

    Raises
    ------
    KeyError
        For a variable without a value, or any other substitution (``$(...)``) left over.

    """
    out = _VAR.sub(lambda m: str(values[m.group(1)]), str(text))
    if '$(' in out:
        raise KeyError(f'unsupported substitution in {text!r}')
    return out


@dataclasses.dataclass(frozen=True)
class LaunchNode:
    """
    One ``node`` action of the launch file.

    Attributes
    ----------
    pkg, exec, name : str
        Package, executable (a console script of the package) and node name.
    args : str
        Command-line arguments before ``--ros-args`` (with ``$(var ...)``).
    takes_params : bool
        Whether the node loads the parameters file (``param: [{from: ...}]``).
    remaps : tuple of (str, str)
        ``(from, to)`` remappings (with ``$(var ...)``).

    """

    pkg: str
    exec: str
    name: str
    args: str
    takes_params: bool
    remaps: tuple

    def entry_point(self) -> str:
        """Return the console script's target ``module:function`` from the package's metadata."""
        for ep in metadata.distribution(self.pkg).entry_points:
            if ep.group == 'console_scripts' and ep.name == self.exec:
                return ep.value
        raise LookupError(f'package {self.pkg} has no executable {self.exec}')

    @property
    def module(self) -> str:
        """Return the module the executable runs (``python -m`` starts it the same way)."""
        return self.entry_point().split(':')[0]

    def ros_args(self, values: dict, params_file=None) -> list:
        """
        Return the arguments after ``--ros-args``: namespace, parameters file, remappings.

        Parameters
        ----------
        values : dict
            Values of the ``$(var ...)`` substitutions (``namespace`` = '' for the root).
        params_file : path, optional
            The parameters file (used when the node takes one).

        """
        ns = values.get('namespace', '')
        out = ['-r', f'__ns:={ns}'] if ns else []
        if self.takes_params and params_file is not None:
            out += ['--params-file', str(params_file)]
        if ns:  # in the root namespace the global names stay global
            for src, dst in self.remaps:
                out += ['-r', f'{substitute(src, values)}:={substitute(dst, values)}']
        return out

    def argv(self, values: dict) -> list:
        """Return the arguments before ``--ros-args``, substituted and split like a shell."""
        quoted = {k: shlex.quote(str(v)) for k, v in values.items()}
        return shlex.split(substitute(self.args, quoted))


@dataclasses.dataclass(frozen=True)
class LaunchDescription:
    """The launch file's declared arguments (name -> default) and its nodes, in order."""

    arguments: dict
    nodes: tuple

    def node(self, name: str) -> LaunchNode:
        """Return the node called ``name``."""
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)


def load(path=LAUNCH_FILE) -> LaunchDescription:
    """
    Read a YAML launch file.

    Raises
    ------
    ValueError
        When it is not a launch file of ``arg`` and ``node`` actions.

    """
    import yaml

    doc = yaml.safe_load(Path(path).read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get('launch'), list):
        raise ValueError(f'{path} is not a YAML launch file (no top-level launch: list)')
    args, nodes = {}, []
    for action in doc['launch']:
        (kind, body), = action.items()
        if kind == 'arg':
            args[body['name']] = body.get('default')
        elif kind == 'node':
            remaps = tuple((r['from'], r['to']) for r in body.get('remap', []))
            nodes.append(LaunchNode(body['pkg'], body['exec'], body['name'],
                                    str(body.get('args', '')), bool(body.get('param')), remaps))
        else:
            raise ValueError(f'{path}: unsupported launch action {kind!r}')
    return LaunchDescription(args, tuple(nodes))
