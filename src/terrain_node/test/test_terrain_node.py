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

"""terrain_node as a real process: slopes per step id, lookahead noise, bad input, SIGINT."""

from __future__ import annotations

import math
import signal

import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray

from metastable import online
from metastable.online import names
from metastable_node_common.loop import step_qos

pytestmark = pytest.mark.ros


def _state(g: int, t_ns: int, msgtype: str = 'StepState'):
    """Return step g's pre-impact state (or ``'StepInfo'``: progress) as the simulator sends it."""
    import metastable_msgs.msg

    m = getattr(metastable_msgs.msg, msgtype)(global_step=g, walk=0, walk_step=g)
    sec, ns = online.split_ns(t_ns)
    m.header.stamp = Time(sec=sec, nanosec=ns)
    m.header.frame_id = 'base_link'
    return m


def _probe(g):
    from metastable_msgs.msg import StepSlope, StepState

    qos = step_qos(1000)
    got = {"slope": [], "diag": []}
    pub = g.node.create_publisher(StepState, names.STATE, qos)
    g.node.create_subscription(StepSlope, names.SLOPE, got["slope"].append, qos)
    g.node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 100)
    return pub, got


def test_terrain_node_serves_the_seeded_stream(ros_graph):
    g = ros_graph
    pub, got = _probe(g)
    proc = g.start(
        [
            "terrain_node",
            "--ros-args",
            "-p",
            "mean_deg:=1.5",
            "-p",
            "seed:=42",
            "-p",
            "lookahead_noise_deg:=0.5",
        ],
        name="terrain",
    )
    g.spin_until(lambda: pub.get_subscription_count() >= 1, 30, "terrain_node to subscribe")
    n = 200
    order = list(range(0, n, 2)) + list(
        range(1, n, 2)
    )  # out of order on purpose: slopes follow the index
    for i, gi in enumerate(order):
        pub.publish(_state(gi, 1000 + 7 * gi))
    g.spin_until(lambda: len(got["slope"]) >= n, 30, "slopes")
    ref = online.TerrainStream(1.5, 1.0, 42, lookahead_noise_deg=0.5)
    by_stamp = {
        online.join_ns(m.header.stamp.sec, m.header.stamp.nanosec): m for m in got["slope"]
    }
    for gi in range(n):
        s = by_stamp[1000 + 7 * gi]
        assert s.header.frame_id == 'world' and s.global_step == gi
        assert s.slope == ref.sample(gi).slope_rad
        assert s.lookahead == ref.sample(gi).lookahead_rad
    assert any(m.lookahead != m.slope for m in by_stamp.values())

    # bad input: a step far beyond anything served gets a logged error and no slope (not millions
    # of draws); the node stays up
    before = len(got["slope"])
    pub.publish(_state(10**7, 7))
    g.spin_until(lambda: len(got["diag"]) >= 1, 20, "error diagnostics")
    assert all("terrain_node" in d.status[0].name for d in got["diag"])
    pub.publish(_state(n, 10**9))
    g.spin_until(lambda: len(got["slope"]) >= before + 1, 20, "slope after bad input")
    assert len(got["slope"]) == before + 1
    assert proc.poll() is None
    assert g.stop(proc, signal.SIGINT) == 0
    out = g.output(proc)
    assert "no slope for step/10000000" in out and "max_jump" in out


def test_terrain_node_replays_a_file_and_rejects_bad_files(ros_graph, tmp_path):
    g = ros_graph
    good = tmp_path / "slopes.txt"
    good.write_text("0.25\n-1\n2.5\n")
    pub, got = _probe(g)
    proc = g.start(
        ["terrain_node", "--ros-args", "-p", f"slope_file:={good}", "-p", "replay_loop:=false"],
        name="terrain",
    )
    g.spin_until(lambda: pub.get_subscription_count() >= 1, 30, "terrain_node to subscribe")
    for gi in range(4):
        pub.publish(_state(gi, 100 + gi))
    g.spin_until(lambda: len(got["slope"]) >= 3 and len(got["diag"]) >= 1, 20, "replayed slopes")
    g.spin_for(0.3)
    assert [m.slope for m in sorted(got["slope"], key=lambda m: m.header.stamp.nanosec)] == [
        math.radians(v) for v in (0.25, -1.0, 2.5)
    ]
    assert "has none" in got["diag"][0].status[0].message
    assert g.stop(proc, signal.SIGTERM) == 0

    bad = tmp_path / "bad.txt"
    bad.write_text("0.3\n")
    proc = g.start(["terrain_node", "--ros-args", "-p", f"slope_file:={bad}"], name="terrain-bad")
    assert proc.wait(30) == 2
    assert "not in the slope set" in g.output(proc)


def test_max_jump_bounds_the_total_not_each_jump(ros_graph):
    """
    max_jump bounds the total of skipped indices, not each jump.

    Issue 12, defect 4: thirty states each max_jump beyond the last were all served (and the
    stream's cache grew by 46 MB); the indices skipped over now count against one budget.
    """
    from rclpy.parameter import Parameter
    from terrain_node.node import TerrainNode

    node = TerrainNode(
        context=ros_graph.context, parameter_overrides=[Parameter("max_jump", value=5000)]
    )
    try:
        for g in range(3):
            node.on_step(_state(g, g * 10**9))
        assert node.published == 3 and node.errors == 0
        for k in range(1, 31):  # each 4,000 beyond the last: within max_jump one by one
            g = 2 + 4000 * k
            node.on_step(_state(g, g * 10**9))
        assert node.published == 4 and node.errors == 29  # only the first jump fits the budget
        assert len(node.stream._slope_blocks) <= (3 + 5000) // 1024 + 1
        node.on_step(_state(4003, 4003 * 10**9))  # the walk goes on from there
        node.on_step(_state(5, 5 * 10**9))  # a repeat or a restarted simulator: no new slopes
        assert node.published == 6
    finally:
        node.destroy_node()


def test_step_index_guard_unit():
    guard = online.StepIndexGuard(10)
    for g in (0, 1, 5, 6):  # skips 3
        guard.check(g)
        guard.served(g)
    guard.check(13)  # skips 6 more: 9 in total
    guard.served(13)
    with pytest.raises(ValueError, match="max_jump=10"):
        guard.check(16)  # would make 11
    guard.check(14)
    guard.check(2)
    with pytest.raises(ValueError):
        online.StepIndexGuard(0)


def test_terrain_node_publishes_the_slopes_ahead_of_the_walk(ros_graph):
    """
    The terrain announces the slopes ahead and tops them up as states come.

    terrain/slopes_ahead: steps [0, ahead_steps) at start, topped up as states come; the values
    are the per-state ones bit for bit.
    """
    from metastable_msgs.msg import SlopesAhead

    g = ros_graph
    pub, got = _probe(g)
    ahead = []
    g.node.create_subscription(SlopesAhead, names.SLOPES_AHEAD, ahead.append, step_qos(1000))
    proc = g.start(
        [
            "terrain_node",
            "--ros-args",
            "-p",
            "seed:=9",
            "-p",
            "lookahead_noise_deg:=0.5",
            "-p",
            "ahead_steps:=100",
            "-p",
            "ahead_block:=40",
        ],
        name="terrain",
    )
    g.spin_until(
        lambda: pub.get_subscription_count() >= 1 and len(ahead) >= 3, 30, "the first slopes ahead"
    )
    assert [m.first_step for m in ahead] == [0, 40, 80]  # covers [0, 100)
    pub.publish(_state(30, 1000))  # within 100 of the end (120): top up to cover 130
    g.spin_until(lambda: len(ahead) >= 4 and len(got["slope"]) >= 1, 20, "the top-up")
    g.spin_for(0.3)
    assert [m.first_step for m in ahead] == [0, 40, 80, 120]
    ref = online.TerrainStream(0.0, 1.0, 9, lookahead_noise_deg=0.5)
    for m in ahead:
        for i, (s, la) in enumerate(zip(m.slope, m.lookahead)):
            assert s == ref.sample(m.first_step + i).slope_rad
            assert la == ref.sample(m.first_step + i).lookahead_rad
    assert got["slope"][0].slope == ahead[0].slope[30]
    # one slope told per state by default: no next lookahead
    assert all(m.lookahead_steps == 1 for m in ahead)
    assert len(got["slope"][0].next_lookahead) == 0
    assert g.stop(proc, signal.SIGINT) == 0


def _progress(g: int, t_ns: int):
    """Return the simulator's biped/progress of step g."""
    return _state(g, t_ns, 'StepInfo')


def test_terrain_node_without_echo_tops_up_from_progress_only(ros_graph):
    """
    echo_states false: no subscription to the states, no terrain/slope, top-ups from progress.

    The slopes ahead follow biped/progress (a step within ahead_steps of the end of what was
    announced); a step far beyond it (a forged or corrupt one) spends the max_jump budget and is
    refused once the budget is spent, with an error, and the node stays up.
    """
    from metastable_msgs.msg import SlopesAhead, StepInfo

    g = ros_graph
    pub_state, got = _probe(g)
    ahead = []
    qos = step_qos(1000)
    g.node.create_subscription(SlopesAhead, names.SLOPES_AHEAD, ahead.append, qos)
    pub = g.node.create_publisher(StepInfo, names.PROGRESS, qos)
    proc = g.start(
        ['terrain_node', '--ros-args', '-p', 'seed:=9', '-p', 'echo_states:=false',
         '-p', 'ahead_steps:=100', '-p', 'ahead_block:=40', '-p', 'max_jump:=5000'],
        name='terrain',
    )
    g.spin_until(
        lambda: pub.get_subscription_count() >= 1 and len(ahead) >= 3, 30, 'the first slopes ahead'
    )
    assert [m.first_step for m in ahead] == [0, 40, 80]
    pub_state.publish(_state(30, 1000))  # nobody listens to the states
    pub.publish(_progress(10, 2000))  # 10 + 100 <= 120: nothing to add
    pub.publish(_progress(30, 3000))  # 30 + 100 > 120: one more block
    g.spin_until(lambda: len(ahead) >= 4, 20, 'the top-up')
    g.spin_for(0.3)
    assert [m.first_step for m in ahead] == [0, 40, 80, 120]
    assert pub_state.get_subscription_count() == 0 and got['slope'] == []
    ref = online.TerrainStream(0.0, 1.0, 9)
    assert [s for m in ahead for s in m.slope] == [ref.sample(i).slope_rad for i in range(160)]
    # a restarted terrain catches up with the simulator within the budget: 3000 is announced
    pub.publish(_progress(3000, 4000))
    g.spin_until(lambda: ahead[-1].first_step + len(ahead[-1].slope) >= 3100, 20, 'catch-up')
    # beyond the budget: refused with an error, nothing drawn
    n = len(ahead)
    pub.publish(_progress(10**7, 5000))
    g.spin_until(lambda: len(got['diag']) >= 1, 20, 'error diagnostics')
    g.spin_for(0.3)
    assert len(ahead) == n and proc.poll() is None
    assert g.stop(proc, signal.SIGINT) == 0
    out = g.output(proc)
    assert 'no slopes ahead for progress at step 10000000' in out and 'max_jump' in out


def test_terrain_node_refuses_to_publish_nothing(ros_graph):
    """echo_states false with ahead_steps 0 would publish no slope: exit 2, naming both."""
    g = ros_graph
    proc = g.start(['terrain_node', '--ros-args', '-p', 'echo_states:=false', '-p',
                    'ahead_steps:=0'], name='terrain')
    assert proc.wait(timeout=60) == 2
    out = g.output(proc)
    assert 'echo_states is false and ahead_steps is 0' in out


def test_terrain_node_tells_two_slopes_per_state(ros_graph):
    """
    lookahead_steps 2: each state is also told the next step's lookahead (gamma[n+1]).

    The next lookahead is that step's own noisy lookahead (TerrainStream.lookaheads_rad), so the
    value told one state early is the one its own state is told, and the slopes ahead say 2.
    """
    from metastable_msgs.msg import SlopesAhead

    g = ros_graph
    pub, got = _probe(g)
    ahead = []
    g.node.create_subscription(SlopesAhead, names.SLOPES_AHEAD, ahead.append, step_qos(1000))
    proc = g.start(
        [
            'terrain_node', '--ros-args', '-p', 'seed:=4', '-p', 'lookahead_noise_deg:=0.5',
            '-p', 'lookahead_steps:=2', '-p', 'ahead_steps:=100', '-p', 'ahead_block:=50',
        ],
        name='terrain',
    )
    g.spin_until(lambda: pub.get_subscription_count() >= 1 and len(ahead) >= 2, 30, 'ahead')
    n = 60
    for gi in range(n):
        pub.publish(_state(gi, 1000 + 3 * gi))
    g.spin_until(lambda: len(got['slope']) >= n, 30, 'slopes')
    ref = online.TerrainStream(0.0, 1.0, 4, lookahead_noise_deg=0.5)
    told_early = {}
    for m in got['slope']:
        gi = m.global_step
        assert m.lookahead == ref.sample(gi).lookahead_rad
        assert list(m.next_lookahead) == [ref.sample(gi + 1).lookahead_rad]
        told_early[gi + 1] = m.next_lookahead[0]
    assert all(told_early[m.global_step] == m.lookahead for m in got['slope'] if m.global_step)
    noisy = [m.next_lookahead[0] != ref.sample(m.global_step + 1).slope_rad for m in got['slope']]
    assert any(noisy)
    assert ahead and all(m.lookahead_steps == 2 for m in ahead)
    assert g.stop(proc, signal.SIGINT) == 0


@pytest.mark.parametrize('value, needle', [
    ('3', 'lookahead_steps must be 1'),
    ('0', 'lookahead_steps must be 1'),
    ('two', "parameter 'lookahead_steps'"),
])
def test_terrain_node_refuses_other_lookahead_steps(ros_graph, value, needle):
    proc = ros_graph.start(['terrain_node', '--ros-args', '-p', f'lookahead_steps:={value}'],
                           name=f'terrain-{value}')
    assert proc.wait(60) == 2
    out = ros_graph.output(proc)
    assert needle in out and 'Traceback' not in out, out
