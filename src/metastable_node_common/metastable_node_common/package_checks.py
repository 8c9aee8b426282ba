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
Checks of a package's metadata for its tests: package.xml declares what the code imports.

An ament_python package declares in package.xml every package its code imports (rosdep keys:
ROS packages by name, Python libraries as ``python3-<name>``); :func:`undeclared_imports` reads
every import of a package's Python files (with ast) and lists those that package.xml does not
declare. The metastable library is declared as ``metastable``, with the libraries the nodes rely
on through it (numpy, scipy, numba).
"""

from __future__ import annotations

import ast
from pathlib import Path
import sys
import xml.etree.ElementTree as ET

# import name -> rosdep key, for the imports whose key is not the import name
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'numba': 'python3-numba',
    'yaml': 'python3-yaml',
    'ruamel': 'python3-ruamel.yaml',
    'rosbags': 'python3-rosbags-pip',
    'mcap': 'python3-mcap-pip',
    'mcap_ros2': 'python3-mcap-ros2-support-pip',
    'matplotlib': 'python3-matplotlib',
    'pytest': 'python3-pytest',
    'setuptools': 'python3-setuptools',
    'ament_flake8': 'ament_flake8',
    'ament_pep257': 'ament_pep257',
}
BUILD_TOOLS = {'setuptools'}  # setup.py's import: ament_python's own buildtool


def imported_modules(package_dir) -> dict:
    """
    Return the top-level modules imported by a package's Python files.

    Parameters
    ----------
    package_dir : path
        The package folder (with package.xml).

    Returns
    -------
    dict
        ``{module: 'test' or 'exec'}``: 'test' when only files under ``test/`` import it.

    """
    root = Path(package_dir)
    out: dict = {}
    for f in sorted(root.rglob('*.py')):
        rel = f.relative_to(root)
        if 'build' in rel.parts:
            continue
        kind = 'test' if rel.parts[0] == 'test' else 'exec'
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            else:
                continue
            for m in mods:
                top = m.split('.')[0]
                if top in sys.stdlib_module_names or top == '__future__':
                    continue
                if out.get(top) != 'exec':
                    out[top] = kind
    return out


def declared(package_dir) -> dict:
    """Return ``{dependency: tag}`` of package.xml (depend, exec_depend, test_depend ...)."""
    tree = ET.parse(Path(package_dir) / 'package.xml')
    return {el.text.strip(): el.tag for el in tree.getroot()
            if el.tag.endswith('depend') and el.text}


def undeclared_imports(package_dir) -> list:
    """
    Return the imports of a package that its package.xml does not declare.

    A module imported by the package's code must be a ``depend`` or ``exec_depend``; one
    imported only by its tests may be a ``test_depend``. The package itself and setuptools (the
    ament_python build tool) need no entry.

    Returns
    -------
    list of str
        ``'<module> (rosdep key <key>, needed as <kind>)'`` for every missing declaration.

    """
    root = Path(package_dir)
    deps = declared(root)
    name = ET.parse(root / 'package.xml').getroot().findtext('name')
    missing = []
    for mod, kind in sorted(imported_modules(root).items()):
        if mod in (name, *BUILD_TOOLS):
            continue
        key = ROSDEP_KEYS.get(mod, mod)
        tag = deps.get(key)
        ok = tag in ('depend', 'exec_depend') or (kind == 'test' and tag == 'test_depend')
        if not ok:
            missing.append(f'{mod} (rosdep key {key}, needed as {kind})')
    return missing
