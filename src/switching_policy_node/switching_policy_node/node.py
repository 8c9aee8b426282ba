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
switching_policy_node: the controller for each step, from an offline policy table.

A thin adapter over :class:`metastable.online.PolicyAgent` (which wraps
``metastable.policy_table``: nearest mesh state by KD-tree in the table's weighted space, then the
table's choice for the lookahead slope). For every pre-impact state on ``biped/pre_impact_state``
(metastable_msgs/StepState) it takes the step's lookahead -- from ``terrain/slopes_ahead`` by the
state's global step (``slopes_ahead``), else from ``terrain/slope`` (metastable_msgs/StepSlope)
joined by header stamp -- and publishes with the state's header and global step:

- ``policy/choice`` (metastable_msgs/PolicyChoice): ``controller`` (1 or 2), ``mesh_index`` (the
  nearest mesh state), ``slope_index`` (into S, of the lookahead used), ``next_slope_index`` (of
  the next step's lookahead used by a two-step table; -1 otherwise), ``mesh_distance`` (the
  squared weighted distance of eq. 15, in the table's d_max units), ``far`` (mesh_distance >
  far_factor * d_max) and ``decision_latency`` [s] (the later input received -> choice ready).

A two-step table (format version 2, ``lookahead_steps`` 2) chooses from the state and two
lookaheads, gamma[n] and gamma[n+1], as ``PolicyTable.choose(state, slope, next_slope)``: the next
one is ``next_lookahead`` of ``terrain/slope``, or the announced lookahead of step g + 1 on
``terrain/slopes_ahead`` (whose ``lookahead_steps`` must say 2; the node waits until step g + 1 is
announced). A terrain that tells one slope per state (its ``lookahead_steps`` 1) cannot feed a
two-step table: every such step is refused with an error naming the remedy (terrain_node
``lookahead_steps:=2``), and no choice is published. A one-step table ignores the next slope.

Bad input (non-finite values, a slope outside S, no usable table) is logged as an error and
reported on /diagnostics; nothing is published for that step and the node keeps running.
``policy_path`` may be changed at run time; a file that does not load is rejected and the current
table is kept.
"""

from __future__ import annotations

from collections import OrderedDict
import sys
import time

from metastable import online
from metastable.online import names
from metastable_node_common import cdr
from metastable_node_common.loop import step_qos
from metastable_node_common.node import LoopNode, stamp_key as _key
from metastable_node_common.runtime import run_node
from rcl_interfaces.msg import SetParametersResult

PROG = 'switching_policy_node'
MAX_PENDING = 1000  # unmatched inputs kept per topic (oldest dropped first)


class SwitchingPolicyNode(LoopNode):
    """The policy of the step loop (see the module docstring); parameters: docs/ros.md."""

    def __init__(self, **kwargs):
        super().__init__(PROG, **kwargs)
        d = self.declare
        d(
            'policy_path',
            '',
            'Policy table (.npz, metastable.policy_table format). Empty = the '
            'default table ($METASTABLE_POLICY, else ./policies/default.npz). May be changed at '
            'run time; a table that does not load is rejected.',
            read_only=False,
        )
        d(
            'far_factor',
            1.0,
            'A state is far from the mesh when its squared weighted distance '
            'exceeds far_factor * d_max of the table (warned, flagged in policy/mesh_distance.y).',
            float_range=(1e-6, 1e6),
        )
        d(
            'far_warn_period_s',
            5.0,
            'At most one far-from-mesh warning per this many seconds '
            '[s] (they are counted anyway).',
            float_range=(0.0, 3600.0),
        )
        d(
            'qos_depth',
            names.STEP_QOS_DEPTH,
            'History depth of the step-loop topics (reliable, transient local, keep last).',
            int_range=(10, 1_000_000),
        )
        d(
            'slopes_ahead',
            False,
            'Take the lookahead of each step from terrain/slopes_ahead '
            "(published ahead by terrain_node, keyed by the state's global_step) instead of "
            'terrain/slope: the choice follows the state without waiting for the terrain.',
        )
        self.slopes_ahead = bool(self.get_parameter('slopes_ahead').value)
        self._ahead: dict[int, float] = {}
        self._ahead_told = 0  # lookahead_steps of the latest terrain/slopes_ahead (0: none yet)
        # step index -> stamps of states whose lookahead is not announced yet
        self._waiting: dict[int, list] = {}
        self._highest = -1  # largest step index decided: announced lookaheads far below it go
        self.far_factor = float(self.get_parameter('far_factor').value)
        self.far_warn_period = float(self.get_parameter('far_warn_period_s').value)
        qos = step_qos(int(self.get_parameter('qos_depth').value))
        # generated at set-up (scripts/build_interfaces.sh)
        from metastable_msgs.msg import PolicyChoice, SlopesAhead, StepSlope, StepState
        self.pub_choice = self.create_publisher(PolicyChoice, names.CHOICE, qos)
        self._states: OrderedDict[int, tuple] = OrderedDict()
        # stamp -> (lookahead [rad], next step's lookahead [rad] or None)
        self._lookaheads: OrderedDict[int, tuple] = OrderedDict()
        self.decisions = 0
        self.far_count = 0
        self._last_far_warn = -1e18
        self.agent = None
        self._load(self.get_parameter('policy_path').value, at_start=True)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # raw: the state's CDR bytes in, the choice's out (cdr; no rclpy message per step)
        self.sub_state = self.create_subscription(
            StepState, names.STATE, self.on_state, qos, raw=True
        )
        if self.slopes_ahead:
            self.sub_lookahead = self.create_subscription(
                SlopesAhead, names.SLOPES_AHEAD, self.on_slopes_ahead, qos
            )
        else:
            self.sub_lookahead = self.create_subscription(
                StepSlope, names.SLOPE, self.on_slope, qos
            )

    # -- table -------------------------------------------------------------------------------
    def _load(self, path: str, at_start: bool = False) -> str | None:
        """Load a table; returns an error text (and keeps the current table) if it fails."""
        try:
            agent = online.PolicyAgent.from_file(path or None, far_factor=self.far_factor)
        except (ValueError, FileNotFoundError, OSError) as exc:
            msg = f'policy table not loaded: {exc}'
            if at_start or self.agent is None:
                msg += ' -- no choices will be published until a table loads (set policy_path)'
            self._error(msg)
            return msg
        self.agent = agent
        meta = agent.metadata
        self.get_logger().info(
            f"policy table {agent.path}: kind {meta.get('policy_kind', '?')}, mesh "
            f"{meta.get('mesh_size', '?')} states, mean {meta.get('mean_deg', '?')} deg, "
            f'far threshold {agent.far_distance:g}, {agent.lookahead_steps}-step lookahead'
        )
        return None

    def _on_set_parameters(self, params):
        for p in params:
            if p.name == 'policy_path':
                err = self._load(p.value)
                if err:
                    return SetParametersResult(successful=False, reason=err)
        return SetParametersResult(successful=True)

    # -- inputs ------------------------------------------------------------------------------
    @staticmethod
    def _remember(d: OrderedDict, key, value):
        d[key] = value
        while len(d) > MAX_PENDING:
            d.popitem(last=False)

    def on_state(self, data: bytes) -> None:
        """Take a pre-impact state (StepState's CDR bytes: q1..q5 [rad], dq1..dq5 [rad/s])."""
        t_in = time.perf_counter()
        try:
            msg = cdr.decode_step_state(data)
        except ValueError as exc:
            self._error(f'unreadable pre-impact state ({len(data)} bytes): {exc}; ignored')
            return
        header = msg['header']
        key = _key(header)
        try:
            x = online.validate_state(msg['position'] + msg['velocity'])
        except ValueError as exc:
            self._error(f'rejected pre-impact state at stamp {key} ns: {exc}', header)
            return
        g = int(msg['global_step'])
        self._remember(self._states, key, (x, header, g))
        if self.slopes_ahead:
            # kept, not popped: a second state claiming the same step (a restarted simulator, a
            # stranger) must not take the lookahead of the real one
            told = self._told_ahead(g)
            if told is None:  # not announced yet: wait for terrain/slopes_ahead
                self._waiting.setdefault(g, []).append(key)
                return
            self._remember(self._lookaheads, key, told)
            self._forget_ahead(g)
        self._try_decide(key, t_in)

    def _told_ahead(self, g: int):
        """
        Return what the policy is told at the state of step ``g`` from the slopes ahead.

        (lookahead of g, lookahead of g + 1 or None); None while it must wait: g not announced,
        or a two-step table and a terrain telling two slopes but g + 1 not announced yet.
        """
        s = self._ahead.get(g)
        if s is None:
            return None
        if self._ahead_told < 2:  # the terrain tells one slope: the next one is not the policy's
            return (s, None)
        nxt = self._ahead.get(g + 1)
        if nxt is None and self.agent is not None and self.agent.lookahead_steps == 2:
            return None
        return (s, nxt)

    def _forget_ahead(self, g: int) -> None:
        """Drop announced lookaheads more than MAX_PENDING steps behind the latest state."""
        if g > self._highest:
            self._highest = g
            if g % MAX_PENDING == 0:
                for k in [k for k in self._ahead if k < g - MAX_PENDING]:
                    del self._ahead[k]

    def on_slopes_ahead(self, msg) -> None:
        """Take the lookaheads [rad] of coming steps, keyed by step index."""
        t_in = time.perf_counter()
        first = int(msg.first_step)
        self._ahead_told = int(msg.lookahead_steps)
        for i, v in enumerate(msg.lookahead):
            try:
                self._ahead[first + i] = online.validate_slope_rad(v, 'lookahead slope')
            except ValueError as exc:
                self._error(f'rejected lookahead ahead for step {first + i}: {exc}')
        for g, keys in list(self._waiting.items()):
            told = self._told_ahead(g)
            if told is not None:
                del self._waiting[g]
                for key in keys:
                    self._remember(self._lookaheads, key, told)
                    self._try_decide(key, t_in)

    def on_slope(self, msg) -> None:
        """Take the stamped lookahead [rad] of one step (terrain round-trip protocol)."""
        t_in = time.perf_counter()
        try:
            s = online.validate_slope_rad(msg.lookahead, 'lookahead slope')
            if len(msg.next_lookahead) > 1:
                raise ValueError(f'{len(msg.next_lookahead)} next lookaheads (at most 1 is told)')
            nxt = (online.validate_slope_rad(msg.next_lookahead[0], 'next lookahead slope')
                   if len(msg.next_lookahead) else None)
        except ValueError as exc:
            self._error(f'rejected lookahead at stamp {_key(msg.header)} ns: {exc}', msg.header)
            return
        key = _key(msg.header)
        self._remember(self._lookaheads, key, (s, nxt))
        self._try_decide(key, t_in)

    def _try_decide(self, key: int, t_in: float) -> None:
        st = self._states.get(key)
        if st is None or key not in self._lookaheads:
            return
        slope, nxt = self._lookaheads.pop(key)
        del self._states[key]
        x, header, g = st
        if self.agent is None:
            self._error(f'no policy table loaded: no choice at stamp {_key(header)} ns', header)
            return
        try:
            dec = self.agent.decide(x, slope, nxt)
        except ValueError as exc:
            self._error(f'no choice at stamp {_key(header)} ns: {exc}', header)
            return
        self.pub_choice.publish(
            cdr.encode_policy_choice(
                stamp_ns=_key(header),
                frame_id=header.frame_id,
                global_step=g,
                controller=dec.controller,
                mesh_index=dec.mesh_index,
                slope_index=dec.slope_index,
                mesh_distance=dec.distance,
                far=dec.far,
                decision_latency=time.perf_counter() - t_in,
                next_slope_index=dec.next_slope_index,
            )
        )
        self.decisions += 1
        if dec.far:
            self.far_count += 1
            now = time.monotonic()
            if now - self._last_far_warn >= self.far_warn_period:
                self._last_far_warn = now
                self.get_logger().warning(
                    f'state at stamp {_key(header)} ns is far from the mesh: squared weighted '
                    f'distance {dec.distance:.4g} > {self.agent.far_distance:.4g} '
                    f'({self.far_count} far states so far)'
                )


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM; returns the exit code."""
    return run_node(PROG, __doc__.strip().splitlines()[0], SwitchingPolicyNode, args,
                    config_errors=())


if __name__ == '__main__':
    sys.exit(main())
