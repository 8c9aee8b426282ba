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
metastable-walk on a two-step table: the terrain tells two slopes per state by itself.

``--policy`` of a version-2 table gives terrain_node ``lookahead_steps`` 2; ``--lookahead-steps``
overrides it for a one-step table (which ignores the second slope) and refuses 1 for a two-step
table or any value but 1 and 2, before any process starts.
"""

from metastable_launch import runner
from metastable_launch.tables import make_threshold_table, make_two_step_table
import pytest


@pytest.fixture(scope='module')
def tables(tmp_path_factory):
    d = tmp_path_factory.mktemp('tables')
    return (make_threshold_table(d / 'one.npz', n_states=20),
            make_two_step_table(d / 'two.npz', n_states=20))


def _resolve(*argv):
    return runner.resolve_config(runner.build_parser().parse_args(list(argv)))


def test_a_two_step_table_turns_on_two_slopes_per_state(tables):
    one, two = tables
    assert _resolve('--policy', str(two))['terrain_node']['lookahead_steps'] == 2
    assert _resolve('--policy', str(one))['terrain_node']['lookahead_steps'] == 1
    params = _resolve('--policy', str(two), '--lookahead-steps', '2', '--no-slopes-ahead')
    assert params['terrain_node']['lookahead_steps'] == 2
    assert params['switching_policy_node']['slopes_ahead'] is False
    # a one-step table may be told two slopes: it reads the first
    assert _resolve('--policy', str(one), '--lookahead-steps', '2')['terrain_node'][
        'lookahead_steps'] == 2


def test_the_runner_refuses_what_cannot_feed_the_table(tables):
    one, two = tables
    with pytest.raises(runner.RunError, match='two-step table .*--lookahead-steps 1') as exc:
        _resolve('--policy', str(two), '--lookahead-steps', '1')
    assert exc.value.code == 2 and str(two) in str(exc.value)
    for bad in ('0', '3'):
        with pytest.raises(runner.RunError, match='^--lookahead-steps must be 1'):
            _resolve('--policy', str(one), '--lookahead-steps', bad)


def test_the_simulator_gets_a_copy_of_the_table_to_guess_from_unless_told_not_to(tables):
    one, _ = tables
    sim = _resolve('--policy', str(one))['biped_sim_node']
    assert sim['speculate_policy_path'] == str(one.resolve()) and sim['speculate'] is True
    off = _resolve('--policy', str(one), '--no-policy-guess')['biped_sim_node']
    assert off['speculate_policy_path'] == ''
