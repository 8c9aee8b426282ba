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
ament's lint checks of the biped_sim_node package: flake8, pep257 and copyright.

flake8 and pep257 run the ament tools themselves (ament_flake8, ament_pep257 with their own
configuration: max line 99, pycodestyle, pyflakes; pydocstyle in ament's convention).
ament_copyright is not on PyPI; its check for this package's one license is done here: a
'Copyright <year> <holder>' line and the Apache License 2.0 notice at the top of every file.
"""

from pathlib import Path
import re

from ament_flake8.main import main_with_errors
from ament_pep257.main import main as pep257_main

PACKAGE = Path(__file__).resolve().parents[1]
EXCLUDE = ['--exclude', str(PACKAGE / 'build')]
COPYRIGHT = re.compile(r'^# Copyright \d{4}(-\d{4})? \S.*$', re.M)
LICENSE = '# Licensed under the Apache License, Version 2.0 (the "License");'


def test_flake8():
    rc, errors = main_with_errors(argv=[str(PACKAGE), *EXCLUDE])
    assert rc == 0, f'{len(errors)} flake8 errors:\n' + '\n'.join(errors)


def test_pep257():
    assert pep257_main(argv=[str(PACKAGE), *EXCLUDE]) == 0, 'docstring errors: see the output'


def test_copyright():
    missing = []
    for f in sorted(PACKAGE.rglob('*.py')):
        if 'build' in f.relative_to(PACKAGE).parts:
            continue
        top = '\n\n'.join(f.read_text().split('\n\n', 2)[:2])
        if not COPYRIGHT.search(top) or LICENSE not in top:
            missing.append(str(f.relative_to(PACKAGE)))
    assert not missing, f'no copyright or license notice in {missing}'


def test_package_xml_declares_every_import():
    from metastable_node_common.package_checks import undeclared_imports

    missing = undeclared_imports(PACKAGE)
    assert not missing, f'package.xml does not declare {missing}'
