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

"""switching_policy_node as a real process: choices by stamp, bad input, missing/corrupt tables."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from std_msgs.msg import Header

from metastable import online, terrain
from metastable.online import names
from metastable_node_common.loop import step_qos

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    pytest.importorskip("metastable.policy_table")
    from metastable_launch.tables import make_threshold_table

    return make_threshold_table(tmp_path_factory.mktemp("tables") / "tiny.npz", n_states=25)


class Probe:
    def __init__(self, g):
        from metastable_msgs.msg import PolicyChoice, StepSlope, StepState

        qos = step_qos(1000)
        self.g = g
        self.choices, self.diag = [], []
        self._state_cls, self._slope_cls = StepState, StepSlope
        self.pub_state = g.node.create_publisher(StepState, names.STATE, qos)
        self.pub_la = g.node.create_publisher(StepSlope, names.SLOPE, qos)
        g.node.create_subscription(PolicyChoice, names.CHOICE, self.choices.append, qos)
        g.node.create_subscription(DiagnosticArray, '/diagnostics', self.diag.append, 100)

    def matched(self):
        return (
            self.pub_state.get_subscription_count() >= 1
            and self.pub_la.get_subscription_count() >= 1
        )

    def header(self, t_ns):
        h = Header()
        sec, ns = online.split_ns(t_ns)
        h.stamp = Time(sec=sec, nanosec=ns)
        h.frame_id = 'base_link'
        return h

    def send(self, gi, t_ns, position=None, velocity=None, slope_rad=0.0, next_rad=None):
        h = self.header(t_ns)
        if position is not None:
            m = self._state_cls(global_step=gi, walk=0, walk_step=gi, position=position,
                                velocity=velocity)
            m.header = h
            self.pub_state.publish(m)
        if slope_rad is not None:
            la = self._slope_cls(global_step=gi, slope=0.0, lookahead=float(slope_rad),
                                 next_lookahead=[] if next_rad is None else [float(next_rad)])
            la.header = h
            self.pub_la.publish(la)


def test_policy_node_chooses_like_the_agent_and_survives_bad_input(ros_graph, table):
    g = ros_graph
    probe = Probe(g)
    proc = g.start(
        ['switching_policy_node', '--ros-args', '-p', f'policy_path:={table}'], name='policy'
    )
    g.spin_until(probe.matched, 30, 'the policy node to subscribe')
    agent = online.PolicyAgent.from_file(table)
    states = agent.table.mesh_states if hasattr(agent.table, 'mesh_states') else None
    rng = np.random.default_rng(1)
    base = np.asarray(states[0] if states is not None else np.zeros(10))
    cases = []
    for i in range(40):
        x = base + 1e-3 * rng.standard_normal(10)
        s = math.radians(float(rng.choice([-3.0, -0.25, 0.0, 0.25, 2.5])))
        cases.append((x, s))
    # lookahead first for half of them: the join is by stamp, not by arrival order
    for i, (x, s) in enumerate(cases):
        if i % 2:
            probe.send(i, 1000 + i, slope_rad=s)
            probe.send(i, 1000 + i, x[:5], x[5:], slope_rad=None)
        else:
            probe.send(i, 1000 + i, x[:5], x[5:], slope_rad=s)
    g.spin_until(lambda: len(probe.choices) >= 40, 30, '40 choices')
    by = {online.join_ns(m.header.stamp.sec, m.header.stamp.nanosec): m for m in probe.choices}
    for i, (x, s) in enumerate(cases):
        dec = agent.decide(x, s)
        m = by[1000 + i]
        assert m.header.frame_id == 'base_link' and m.global_step == i
        assert (m.controller, m.mesh_index, m.slope_index) == (
            dec.controller,
            dec.mesh_index,
            dec.slope_index,
        )
        assert m.mesh_distance == dec.distance and m.far == dec.far
        assert m.next_slope_index == -1  # a one-step table reads one slope
        assert 0 < m.decision_latency < 0.5  # [s]
    assert {int(m.controller) for m in probe.choices} == {1, 2}

    # bad input: each gets a logged error and a diagnostic, no choice; the node stays up
    n_before = len(probe.choices)
    x = cases[0][0]
    probe.send(101, 5001, np.r_[x[:4], np.nan], x[5:], slope_rad=0.0)  # NaN
    probe.send(102, 5002, x[:5], x[5:], slope_rad=math.radians(15.0))  # slope outside S
    probe.send(103, 5003, x[:5], x[5:], slope_rad=float('nan'))  # NaN slope
    probe.send(104, 5004, x[:5], np.r_[np.inf, x[6:]], slope_rad=0.0)  # infinite velocity
    probe.pub_state.publish(b'\x00\x01\x00\x00' + bytes(20))  # no StepState: an empty frame_id
    g.spin_until(lambda: len(probe.diag) >= 5, 20, 'five error diagnostics')
    g.spin_for(0.5)
    assert len(probe.choices) == n_before, 'a choice was published for bad input'
    out = g.output(proc)
    for needle in ('non-finite values', 'outside the slope set', 'must be finite',
                   'unreadable pre-impact state (24 bytes): StepState: header.frame_id is not a '
                   'terminated string; ignored'):
        assert needle in out, needle
    assert all(d.status[0].level == DiagnosticStatus.ERROR for d in probe.diag)
    probe.send(105, 5005, x[:5], x[5:], slope_rad=0.0)
    g.spin_until(lambda: len(probe.choices) == n_before + 1, 20, 'a choice after the bad input')
    assert proc.poll() is None
    assert g.stop(proc, signal.SIGINT) == 0


def _set_policy_path(g, value: str):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    cli = g.node.create_client(SetParameters, "/switching_policy_node/set_parameters")
    g.spin_until(lambda: cli.service_is_ready(), 40, "the parameter service")
    fut = cli.call_async(
        SetParameters.Request(
            parameters=[
                Parameter(
                    name="policy_path",
                    value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value),
                )
            ]
        )
    )
    g.spin_until(fut.done, 40, "set_parameters")
    return fut.result().results[0]


@pytest.mark.parametrize("start_with", ["missing", "corrupt"])
def test_policy_node_without_a_usable_table_stays_alive_and_silent(
    ros_graph, table, tmp_path, start_with
):
    g = ros_graph
    bad = tmp_path / "table.npz"
    if start_with == "corrupt":
        bad.write_bytes(b"this is not an npz file")
    probe = Probe(g)
    proc = g.start(
        ["switching_policy_node", "--ros-args", "-p", f"policy_path:={bad}"], name="policy"
    )
    g.spin_until(probe.matched, 30, "the policy node to subscribe")
    x = np.zeros(10)
    probe.send(0, 10, x[:5], x[5:], slope_rad=0.0)
    g.spin_until(lambda: len(probe.diag) >= 1, 20, "an error diagnostic")
    g.spin_for(0.5)
    assert probe.choices == [] and proc.poll() is None
    out = g.output(proc)
    assert "policy table not loaded" in out and str(bad) in out
    if start_with == "missing":
        assert "does not exist" in out

    # a corrupt table set at run time is rejected with the reason; a good one is taken
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 truncated zip")
    res = _set_policy_path(g, str(corrupt))
    assert not res.successful and "policy table not loaded" in res.reason
    res = _set_policy_path(g, str(table))
    assert res.successful, res.reason
    probe.send(1, 20, x[:5], x[5:], slope_rad=0.0)
    g.spin_until(lambda: len(probe.choices) == 1, 20, "a choice once a table is loaded")
    assert g.stop(proc, signal.SIGTERM) == 0


@pytest.fixture(scope='module')
def two_step_table(tmp_path_factory):
    from metastable_launch.tables import make_two_step_table

    return make_two_step_table(tmp_path_factory.mktemp('tables') / 'two_step.npz', n_states=25)


def _stamp(m):
    return online.join_ns(m.header.stamp.sec, m.header.stamp.nanosec)


def test_policy_node_chooses_from_two_slopes_with_a_two_step_table(ros_graph, two_step_table):
    """
    A version-2 table chooses from (state, gamma[n], gamma[n+1]) as PolicyTable.choose does.

    The terrain round trip (terrain/slope with next_lookahead); a state told one slope only is
    refused with an error naming the remedy, no choice, and the node stays up.
    """
    from metastable.io.policy_table import load_policy_table

    g = ros_graph
    probe = Probe(g)
    proc = g.start(
        ['switching_policy_node', '--ros-args', '-p', f'policy_path:={two_step_table}'],
        name='policy',
    )
    g.spin_until(probe.matched, 30, 'the policy node to subscribe')
    table = load_policy_table(two_step_table)
    rng = np.random.default_rng(4)
    cases = []
    for i in range(40):
        x = table.mesh_states[i % len(table)] + 1e-3 * rng.standard_normal(10)
        s, n = (math.radians(float(v)) for v in rng.choice([-2.0, -0.5, 0.0, 0.75, 2.0], 2))
        cases.append((x, s, n))
        probe.send(i, 1000 + i, x[:5], x[5:], slope_rad=s, next_rad=n)
    g.spin_until(lambda: len(probe.choices) >= 40, 30, '40 choices')
    by = {_stamp(m): m for m in probe.choices}
    for i, (x, s, n) in enumerate(cases):
        c, dist, idx = table.choose(x, math.degrees(s), math.degrees(n))
        m = by[1000 + i]
        assert (m.controller, m.mesh_index, m.mesh_distance) == (c, idx, dist)
        assert m.next_slope_index == terrain.slope_index(math.degrees(n))
        assert m.slope_index == terrain.slope_index(math.degrees(s))
    # the next slope decides some of them: the same slope now, a different one next
    assert {int(m.controller) for m in probe.choices} == {1, 2}
    assert any(table.choose(x, math.degrees(s), 2.0)[0]
               != table.choose(x, math.degrees(s), -2.0)[0] for x, s, _ in cases)

    x = cases[0][0]
    probe.send(200, 9000, x[:5], x[5:], slope_rad=0.0)  # a terrain telling one slope
    g.spin_until(lambda: len(probe.diag) >= 1, 20, 'the error diagnostic')
    g.spin_for(0.3)
    assert len(probe.choices) == 40
    text = probe.diag[0].status[0].message
    assert 'two-step policy table' in text and 'lookahead_steps:=2' in text, text
    probe.send(201, 9001, x[:5], x[5:], slope_rad=0.0, next_rad=0.0)
    g.spin_until(lambda: len(probe.choices) == 41, 20, 'a choice once both slopes are told')
    assert g.stop(proc, signal.SIGINT) == 0


def test_policy_node_takes_both_slopes_from_the_slopes_ahead(ros_graph, two_step_table, table):
    """
    With slopes_ahead, a two-step table waits until step g + 1 is announced too.

    The terrain's lookahead_steps on terrain/slopes_ahead must say 2; a terrain that says 1 gets
    the error; a one-step table decides as before from the same messages.
    """
    from metastable.io.policy_table import load_policy_table
    from metastable_msgs.msg import SlopesAhead

    g = ros_graph
    probe = Probe(g)
    pub_ahead = g.node.create_publisher(SlopesAhead, names.SLOPES_AHEAD, step_qos(1000))
    proc = g.start(
        ['switching_policy_node', '--ros-args', '-p', f'policy_path:={two_step_table}',
         '-p', 'slopes_ahead:=true'],
        name='policy',
    )
    g.spin_until(lambda: pub_ahead.get_subscription_count() >= 1
                 and probe.pub_state.get_subscription_count() >= 1, 30, 'the policy node')
    tab = load_policy_table(two_step_table)
    la = [math.radians(v) for v in (-2.0, 1.5, 2.0, -2.0, 0.5, -1.5)]

    def announce(first, values, told=2):
        m = SlopesAhead(first_step=first, slope=values, lookahead=values, lookahead_steps=told)
        pub_ahead.publish(m)

    announce(0, la[:3])
    x = tab.mesh_states[3]
    for gi in range(3):
        probe.send(gi, 100 + gi, x[:5], x[5:], slope_rad=None)
    g.spin_until(lambda: len(probe.choices) >= 2, 20, 'choices of steps 0 and 1')
    g.spin_for(0.5)
    assert len(probe.choices) == 2, 'step 2 must wait for the lookahead of step 3'
    announce(3, la[3:])
    g.spin_until(lambda: len(probe.choices) >= 3, 20, 'the choice of step 2')
    by = {m.global_step: m for m in probe.choices}
    for gi in range(3):
        c, dist, idx = tab.choose(x, math.degrees(la[gi]), math.degrees(la[gi + 1]))
        assert (by[gi].controller, by[gi].mesh_index, by[gi].mesh_distance) == (c, idx, dist)
    assert [by[gi].controller for gi in range(3)] == [1, 2, 2]  # mean slope: -0.25, 1.75, 0

    announce(10, la[:3], told=1)  # a terrain that tells one slope per state
    probe.send(10, 200, x[:5], x[5:], slope_rad=None)
    g.spin_until(lambda: len(probe.diag) >= 1, 20, 'the error diagnostic')
    assert 'lookahead_steps:=2' in probe.diag[0].status[0].message
    # a one-step table set at run time decides from the same messages (gamma[n] only)
    assert _set_policy_path(g, str(table)).successful
    probe.send(11, 300, x[:5], x[5:], slope_rad=None)
    g.spin_until(lambda: any(m.global_step == 11 for m in probe.choices), 20, 'step 11')
    m11 = next(m for m in probe.choices if m.global_step == 11)
    assert m11.controller == online.PolicyAgent.from_file(table).decide(x, la[1]).controller
    assert g.stop(proc, signal.SIGINT) == 0
