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

from metastable import online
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

    def send(self, gi, t_ns, position=None, velocity=None, slope_rad=0.0):
        h = self.header(t_ns)
        if position is not None:
            m = self._state_cls(global_step=gi, walk=0, walk_step=gi, position=position,
                                velocity=velocity)
            m.header = h
            self.pub_state.publish(m)
        if slope_rad is not None:
            la = self._slope_cls(global_step=gi, slope=0.0, lookahead=float(slope_rad))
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
        assert 0 < m.decision_latency < 0.5  # [s]
    assert {int(m.controller) for m in probe.choices} == {1, 2}

    # bad input: each gets a logged error and a diagnostic, no choice; the node stays up
    n_before = len(probe.choices)
    x = cases[0][0]
    probe.send(101, 5001, np.r_[x[:4], np.nan], x[5:], slope_rad=0.0)  # NaN
    probe.send(102, 5002, x[:5], x[5:], slope_rad=math.radians(15.0))  # slope outside S
    probe.send(103, 5003, x[:5], x[5:], slope_rad=float('nan'))  # NaN slope
    probe.send(104, 5004, x[:5], np.r_[np.inf, x[6:]], slope_rad=0.0)  # infinite velocity
    g.spin_until(lambda: len(probe.diag) >= 4, 20, 'four error diagnostics')
    g.spin_for(0.5)
    assert len(probe.choices) == n_before, 'a choice was published for bad input'
    out = g.output(proc)
    for needle in ('non-finite values', 'outside the slope set', 'must be finite'):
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
