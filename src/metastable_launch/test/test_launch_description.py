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
The launch description a ROS user reads is the one metastable-walk runs.

``launch/walk.launch.yaml`` is written for ``ros2 launch`` (``launch`` itself is not installable
here); the runner reads it for its process list. These checks keep the file runnable: its
executables are console scripts of its packages, the parameters the runner gives each node are
ones the node declares, its remappings are the runner's, and the shipped default parameters
file is what the runner would give.
"""

import ast
from importlib import import_module
from pathlib import Path

from metastable_launch import launch_file, runner, topics as T
import yaml

DESC = launch_file.load()


def _declared_parameters(module) -> set:
    tree = ast.parse(Path(import_module(module).__file__).read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else getattr(f, 'attr', '')
            value = node.args[0].value
            if name in ('d', 'declare', 'declare_parameter') and isinstance(value, str):
                out.add(value)
    return out


def test_every_node_is_a_console_script_of_its_package():
    assert [n.name for n in DESC.nodes] == ['metastable_recorder', 'switching_policy_node',
                                            'terrain_node', 'biped_sim_node']
    for n in DESC.nodes:
        module, func = n.entry_point().split(':')
        assert callable(getattr(import_module(module), func)), n
        assert n.module == module


def test_the_runner_starts_what_the_launch_file_lists():
    assert runner.LOOP_NODES == ('switching_policy_node', 'terrain_node', 'biped_sim_node')
    assert runner.RECORDER_NODE == 'metastable_recorder'


def test_parameters_the_runner_gives_are_declared_by_the_nodes(tmp_path):
    params = runner.launch_default_params()
    for n in DESC.nodes:
        if not n.takes_params:
            continue
        given = set(params[f'/**/{n.name}']['ros__parameters'])
        missing = given - _declared_parameters(n.module)
        assert not missing, f'{n.name} does not declare {missing}'


def test_remappings_are_the_runners():
    for n in DESC.nodes:
        if n.takes_params:
            got = n.ros_args({'namespace': '/walk_1'})
            assert got == T.ros_remap_args('/walk_1'), n.name
            assert n.ros_args({'namespace': ''}) == []
    rec = DESC.node('metastable_recorder')
    assert rec.argv({'bag': 'b', 'namespace': ''}) == ['b', '--namespace', '']


def test_shipped_default_parameters_are_the_runners():
    path = Path(launch_file.LAUNCH_FILE).parents[1] / 'config' / 'walk_params.yaml'
    assert yaml.safe_load(path.read_text()) == runner.launch_default_params()
    assert DESC.arguments['params_file'].endswith('/config/walk_params.yaml')
