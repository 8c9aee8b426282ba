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
biped_sim_node as a real process with the real step map.

biped_sim_node as a real process (real step map): waits for peers, steps exactly like the
in-process session, rejects bad inputs without stepping, reports falls and walk statistics.
"""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock

from metastable.online import names
from metastable_node_common.loop import step_qos
from metastable import online

pytestmark = pytest.mark.ros

GAIT_SLOPE_DEG = -2.0


def _stamp(h) -> int:
    return online.join_ns(h.stamp.sec, h.stamp.nanosec)


class Peer:
    """Plays terrain and policy for the simulator: answers every state (or only when told to)."""

    def __init__(self, g, slopes_deg, controllers, auto=True):
        from metastable_msgs.msg import PolicyChoice, StepSlope, StepState

        qos = step_qos(1000)
        self.g = g
        self.slopes = slopes_deg
        self.controllers = controllers
        self.auto = auto
        self.states, self.falls, self.stats, self.clock, self.diag = [], [], [], [], []
        self._slope_cls, self._choice_cls = StepSlope, PolicyChoice
        self.pub_slope = g.node.create_publisher(StepSlope, names.SLOPE, qos)
        self.pub_choice = g.node.create_publisher(PolicyChoice, names.CHOICE, qos)
        g.node.create_subscription(StepState, names.STATE, self.on_state, qos)
        g.node.create_subscription(DiagnosticArray, names.FALL, self.falls.append, qos)
        g.node.create_subscription(DiagnosticArray, names.STATS, self.stats.append, qos)
        g.node.create_subscription(Clock, names.CLOCK, self.clock.append, qos)
        g.node.create_subscription(DiagnosticArray, '/diagnostics', self.diag.append, 100)

    def send(self, header, slope_rad=None, controller=None):
        if slope_rad is not None:
            m = self._slope_cls(slope=float(slope_rad), lookahead=0.0)
            m.header = header
            self.pub_slope.publish(m)
        if controller is not None:
            m = self._choice_cls(controller=int(controller))
            m.header = header
            self.pub_choice.publish(m)

    def on_state(self, m):
        self.states.append(m)
        if self.auto:
            g = int(m.global_step)
            self.send(
                m.header,
                math.radians(self.slopes[g % len(self.slopes)]),
                self.controllers[g % len(self.controllers)],
            )


def test_sim_node_walks_like_the_session_and_rejects_bad_inputs(ros_graph):
    g = ros_graph
    rng = np.random.default_rng(0)
    slopes = list(
        np.round(rng.normal(GAIT_SLOPE_DEG, 1.5, 400) * 4) / 4
    )  # on S, some too steep for zeta_1
    controllers = [1] * 400
    peer = Peer(g, slopes, controllers, auto=False)
    sim = g.start(
        [
            "biped_sim_node",
            "--ros-args",
            "-p",
            f"gait_slope_deg:={GAIT_SLOPE_DEG}",
            "-p",
            "max_steps:=150",
            "-p",
            "max_falls:=3",
            "-p",
            "expected_state_subscribers:=2",
        ],
        name="sim",
    )
    # only one subscriber (this probe) but two expected: no step may be taken
    g.spin_for(4.0)
    assert peer.states == [] and sim.poll() is None
    from metastable_msgs.msg import StepState

    extra = g.node.create_subscription(StepState, names.STATE, lambda m: None, step_qos(1000))
    g.spin_until(lambda: len(peer.states) == 1, 60, "the first state once the peers are matched")
    first = peer.states[0]
    assert first.header.frame_id == "base_link"
    assert (first.global_step, first.walk, first.walk_step) == (0, 0, 0)
    assert _stamp(first.header) == 0

    # bad inputs for step 0: each is rejected with an error, no step is taken
    h = first.header
    peer.send(h, slope_rad=float("nan"))
    peer.send(h, slope_rad=math.radians(12.0))
    peer.send(h, controller=3)
    peer.send(h, controller=0)
    wrong = type(h)()
    wrong.stamp.sec, wrong.stamp.nanosec = 99, 0
    wrong.frame_id = h.frame_id
    peer.send(wrong, slope_rad=0.0, controller=1)
    g.spin_until(lambda: len(peer.diag) >= 5, 20, "five error diagnostics")
    g.spin_for(0.5)
    assert len(peer.states) == 1, "a bad input made the simulator step"
    out = g.output(sim)
    for needle in (
        "rejected slope",
        "must be finite",
        "outside the slope set",
        "rejected choice",
        "controller must be 1 or 2",
        "does not belong to the step",
    ):
        assert needle in out, needle

    # now answer properly: the walk runs to its end
    peer.auto = True
    peer.send(h, math.radians(slopes[0]), controllers[0])
    g.spin_until(
        lambda: any(
            kv.key == "done" and kv.value == "true"
            for m in peer.stats
            for kv in m.status[0].values
        ),
        120,
        "the end of the run",
    )
    g.spin_for(0.3)

    # the same walk in process, through the same session core and the real step map
    sess = online.SimulatorSession.from_gait(1, GAIT_SLOPE_DEG, max_steps=150, max_falls=3)
    ref_states, ref_stamps, ref_ids, ref_falls = [], [], [], []
    while not sess.finished:
        cur = sess.current
        ref_states.append(cur.state.copy())
        ref_stamps.append(cur.sim_time_ns)
        ref_ids.append(online.format_step_id(cur.global_step, cur.walk, cur.walk_step))
        out = sess.apply(
            controllers[cur.global_step % 400], math.radians(slopes[cur.global_step % 400])
        )
        if out.failed:
            ref_falls.append((cur.sim_time_ns, out.reason))
    got = np.array([list(m.position) + list(m.velocity) for m in peer.states])
    assert len(peer.states) == len(ref_states)
    assert np.array_equal(got, np.array(ref_states)), "states differ from the in-process session"
    assert [_stamp(m.header) for m in peer.states] == ref_stamps
    assert [online.format_step_id(m.global_step, m.walk, m.walk_step)
            for m in peer.states] == ref_ids
    assert {m.header.frame_id for m in peer.states} == {"base_link"}
    assert [(_stamp(m.header), m.status[0].message) for m in peer.falls] == ref_falls
    assert [_stamp(m.header) for m in peer.states] == [
        online.join_ns(c.clock.sec, c.clock.nanosec) for c in peer.clock
    ]
    done = {kv.key: kv.value for kv in peer.stats[-1].status[0].values}
    assert (
        int(done["total_steps"]) == sess.total_steps
        and int(done["total_falls"]) == sess.total_falls
    )
    assert len(peer.stats) == len(sess.walks)
    assert sim.poll() is None
    assert g.stop(sim, signal.SIGINT) == 0
    del extra


def _policy_peer(g, choose):
    """Answer every pre-impact state with the controller ``choose(state message)``."""
    from metastable_msgs.msg import PolicyChoice, StepState

    qos = step_qos(1000)
    states = []
    pub_choice = g.node.create_publisher(PolicyChoice, names.CHOICE, qos)

    def on_state(m):
        states.append(m)
        c = PolicyChoice(controller=int(choose(m)), global_step=m.global_step)
        c.header = m.header
        pub_choice.publish(c)

    g.node.create_subscription(StepState, names.STATE, on_state, qos)
    return states, pub_choice


def _slopes_peer(g):
    """Stand in for the terrain: (publisher of terrain/slopes_ahead, announce(first, n))."""
    from metastable_msgs.msg import SlopesAhead

    pub_ahead = g.node.create_publisher(SlopesAhead, names.SLOPES_AHEAD, step_qos(1000))

    def announce(first, n):
        m = SlopesAhead(first_step=first, lookahead_steps=1)
        m.slope = [0.0] * n
        m.lookahead = [0.0] * n
        pub_ahead.publish(m)

    return pub_ahead, announce


def _table_policy_peer(g, tmp_path):
    """
    Stand in for a policy deciding from a threshold table, and take the walk statistics.

    Returns (the table's path, the states received, the biped/walk_stats messages).
    """
    from metastable_launch.tables import make_threshold_table

    table = make_threshold_table(tmp_path / 'table.npz', n_states=20, threshold_deg=0.5)
    agent = online.PolicyAgent.from_file(table)
    states, _ = _policy_peer(
        g, lambda m: agent.decide(np.r_[m.position, m.velocity], 0.0).controller
    )
    stats = []
    g.node.create_subscription(DiagnosticArray, names.STATS, stats.append, step_qos(1000))
    return table, states, stats


def test_sim_node_tells_its_progress_for_the_slopes_ahead(ros_graph):
    """
    With slopes_ahead the simulator tells its step on biped/progress.

    At the first state, every progress_every_steps states, and at a state whose slope is not
    announced yet (the simulator then waits for it); header = the state's.
    """
    from metastable_msgs.msg import StepInfo

    g = ros_graph
    progress = []
    states, pub_choice = _policy_peer(g, lambda m: 1)
    _, announce = _slopes_peer(g)
    g.node.create_subscription(StepInfo, names.PROGRESS, progress.append, step_qos(1000))
    announce(0, 25)
    sim = g.start(
        ['biped_sim_node', '--ros-args', '-p', 'max_steps:=40', '-p', 'slopes_ahead:=true',
         '-p', 'progress_every_steps:=10', '-p', 'expected_state_subscribers:=1'],
        name='sim',
    )
    g.spin_until(lambda: len(states) >= 26, 60, 'the walk up to the first slope not announced')
    g.spin_for(0.5)
    assert len(states) == 26  # state 25 waits for its slope
    assert [m.global_step for m in progress] == [0, 10, 20, 25]
    by_step = {m.global_step: m for m in states}
    for m in progress:
        assert m.header == by_step[m.global_step].header
        assert (m.walk, m.walk_step) == (0, m.global_step)
    pub_choice.publish(b'\x00\x01\x00\x00\x07')  # bytes that are no PolicyChoice: named, ignored
    g.spin_for(0.3)
    announce(25, 30)
    g.spin_until(lambda: len(states) >= 40, 60, 'the rest of the walk')
    g.spin_for(0.3)
    assert [m.global_step for m in progress] == [0, 10, 20, 25, 35]
    assert g.stop(sim, signal.SIGINT) == 0
    out = g.output(sim)  # (the transport pads the 5 bytes to a multiple of 4)
    assert 'unreadable choice (8 bytes): PolicyChoice: truncated in header.stamp' in out


def test_sim_node_guesses_every_choice_from_a_copy_of_the_table(ros_graph, tmp_path):
    """
    speculate_policy_path: where the counts are unsure, the guess is the table's own choice.

    With speculate_min_confidence 1 the counts are never sure enough (a Laplace prior), so every
    step is computed ahead for the table's controller: all of them hits when the policy decides
    from the same table, as the walk statistics say.
    """
    g = ros_graph
    table, _, stats = _table_policy_peer(g, tmp_path)
    _, announce = _slopes_peer(g)
    announce(0, 40)
    sim = g.start(
        ['biped_sim_node', '--ros-args', '-p', 'max_steps:=30', '-p', 'slopes_ahead:=true',
         '-p', 'expected_state_subscribers:=1', '-p', 'speculate_min_confidence:=1.0',
         '-p', f'speculate_policy_path:={table}', '-p', 'reset_on_fall:=false'],
        name='sim-guess',
    )
    g.spin_until(lambda: any(_values(m).get('done') == 'true' for m in stats), 60, 'the walk')
    v = _values(stats[-1])
    decisions = int(v['total_steps']) + int(v['total_falls'])
    assert decisions >= 1 and int(v['prefetch_hits']) == decisions  # every step guessed, right
    assert int(v['prefetch_misses']) == 0
    assert g.stop(sim, signal.SIGINT) == 0
    assert f'guesses the choice from {table}' in g.output(sim)


def test_sim_node_holds_its_first_state_until_it_has_that_steps_slope(ros_graph, tmp_path):
    """
    first_slope_wait_s: with slopes_ahead the first state waits for its slope after the match.

    A terrain matched before its first slopes ahead arrive: the first state comes only after
    them, so its step is computed ahead like every other (had its choice come first, there would
    have been no slope to guess with, and that step would have been computed only on apply).
    """
    g = ros_graph
    table, states, stats = _table_policy_peer(g, tmp_path)
    pub_ahead, announce = _slopes_peer(g)
    sim = g.start(
        ['biped_sim_node', '--ros-args', '-p', 'max_steps:=10', '-p', 'slopes_ahead:=true',
         '-p', 'expected_state_subscribers:=1', '-p', 'speculate_min_confidence:=1.0',
         '-p', f'speculate_policy_path:={table}', '-p', 'first_slope_wait_s:=60.0'],
        name='sim-hold',
    )
    g.spin_until(lambda: pub_ahead.get_subscription_count() >= 1, 60, 'the match')
    g.spin_for(1.0)
    assert states == []  # matched, but its slope has not come
    announce(0, 20)
    g.spin_until(lambda: any(_values(m).get('done') == 'true' for m in stats), 60, 'the walk')
    v = _values(stats[-1])
    decisions = int(v['total_steps']) + int(v['total_falls'])
    assert decisions == 10 and int(v['prefetch_hits']) == 10 and int(v['prefetch_misses']) == 0
    assert g.stop(sim, signal.SIGINT) == 0


def test_sim_node_starts_without_the_first_slope_after_first_slope_wait_s(ros_graph):
    """A matched terrain that sends no slopes ahead: the walk starts anyway and tells its step."""
    from metastable_msgs.msg import StepInfo

    g = ros_graph
    progress = []
    states, _ = _policy_peer(g, lambda m: 1)
    pub_ahead, announce = _slopes_peer(g)
    g.node.create_subscription(StepInfo, names.PROGRESS, progress.append, step_qos(1000))
    sim = g.start(
        ['biped_sim_node', '--ros-args', '-p', 'max_steps:=3', '-p', 'slopes_ahead:=true',
         '-p', 'expected_state_subscribers:=1', '-p', 'first_slope_wait_s:=0.2'],
        name='sim-nowait',
    )
    g.spin_until(lambda: len(states) >= 1 and len(progress) >= 1, 60, 'the first state')
    assert pub_ahead.get_subscription_count() >= 1
    assert [m.global_step for m in states] == [0] and progress[0].global_step == 0
    announce(0, 5)  # the state waits for its slope as before
    g.spin_until(lambda: len(states) >= 3, 60, 'the walk')
    assert g.stop(sim, signal.SIGINT) == 0


def _values(arr) -> dict:
    return {kv.key: kv.value for kv in arr.status[0].values}


def test_sim_node_bad_parameters_exit_cleanly(ros_graph):
    g = ros_graph
    p = g.start(
        ["biped_sim_node", "--ros-args", "-p", "model_config_json:='{\"bogus\": 1}'"],
        name="sim-bad",
    )
    assert p.wait(60) == 2
    assert "unknown model option" in g.output(p)
    p = g.start(
        ["biped_sim_node", "--ros-args", "-p", "initial_state:=[0.1, 0.2]"], name="sim-bad2"
    )
    assert p.wait(60) == 2
    assert "10 values" in g.output(p)
    p = g.start(
        ["biped_sim_node", "--ros-args", "-p", "slopes_ahead:=true",
         "-p", "speculate_policy_path:=/nonexistent/table.npz"], name="sim-bad3"
    )
    assert p.wait(60) == 2
    assert "policy table /nonexistent/table.npz does not exist" in g.output(p)
