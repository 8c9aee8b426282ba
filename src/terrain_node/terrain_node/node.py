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
terrain_node: the slope of every step, for the simulator (true) and the policy (lookahead).

A thin adapter over :class:`metastable.online.TerrainStream`. With ``echo_states`` (the terrain
round trip), for every pre-impact state on ``biped/pre_impact_state`` (metastable_msgs/StepState:
the state's global step index and its stamp) it publishes ``terrain/slope``
(metastable_msgs/StepSlope: ``slope`` = true slope, ``lookahead`` = the slope the policy is told
[rad], positive uphill) with the state's stamp, its global step and frame_id ``world``. The
slope depends only on the seed and the global step index.
With ``lookahead_steps`` 2 the policy is told two slopes per state, gamma[n] and gamma[n+1] (for
a two-step table): ``next_lookahead`` holds the lookahead of the next step
(``TerrainStream.lookaheads_rad``: that step's own noise draw), and ``terrain/slopes_ahead`` says
``lookahead_steps`` 2.

With ``ahead_steps > 0`` it also publishes the slopes of coming steps on ``terrain/slopes_ahead``
(metastable_msgs/SlopesAhead, keyed by global step index): steps [0, ahead_steps) at start, then
``ahead_block`` more whenever a step announced on ``biped/progress`` (metastable_msgs/StepInfo,
sent by the simulator every ``progress_every_steps`` states) or an echoed state comes within
``ahead_steps`` of the end of what has been published. A simulator and a policy that read them
(their ``slopes_ahead`` parameter) never wait for the terrain, and with ``echo_states`` false
the terrain takes no part in a step at all: ``metastable-walk`` runs it so, and the recording
holds every step's slope in ``terrain/slopes_ahead`` (``metastable.io.recording.step_table``
joins them by step index).
"""

from __future__ import annotations

import array
import sys

from metastable import online
from metastable.online import names
from metastable_node_common.loop import step_qos
from metastable_node_common.node import LoopNode
from metastable_node_common.runtime import run_node
from rclpy.exceptions import ParameterException

PROG = 'terrain_node'


class TerrainNode(LoopNode):
    """The terrain of the step loop (see the module docstring); parameters: docs/ros.md."""

    def __init__(self, **kwargs):
        super().__init__(PROG, **kwargs)
        self._declare()
        p = {
            n: self.get_parameter(n).value
            for n in (
                'mean_deg',
                'sigma_deg',
                'seed',
                'discretisation',
                'slope_file',
                'replay_loop',
                'lookahead_noise_deg',
                'qos_depth',
                'max_jump',
                'ahead_steps',
                'ahead_block',
                'lookahead_steps',
                'echo_states',
            )
        }
        if not p['echo_states'] and p['ahead_steps'] == 0:
            raise ValueError(
                'terrain_node would publish no slope: echo_states is false and ahead_steps is 0'
            )
        self.lookahead_steps = online.check_lookahead_steps(p['lookahead_steps'])
        if p['slope_file']:
            self.stream = online.TerrainStream.from_file(
                p['slope_file'],
                seed=p['seed'],
                lookahead_noise_deg=p['lookahead_noise_deg'],
                replay_loop=p['replay_loop'],
            )
            src = f"replaying {p['slope_file']}"
        else:
            self.stream = online.TerrainStream(
                p['mean_deg'],
                p['sigma_deg'],
                p['seed'],
                lookahead_noise_deg=p['lookahead_noise_deg'],
                discretisation=p['discretisation'],
            )
            src = (
                f"N({p['mean_deg']:g}, {p['sigma_deg']:g}^2) deg on S ({p['discretisation']}), "
                f"seed {p['seed']}"
            )
        qos = step_qos(p['qos_depth'])
        # generated at set-up (scripts/build_interfaces.sh)
        from metastable_msgs.msg import StepInfo, StepSlope, StepState

        self._slope_cls = StepSlope
        self.echo_states = bool(p['echo_states'])
        self.pub_slope = self.sub_state = self.sub_progress = None
        if self.echo_states:
            self.pub_slope = self.create_publisher(StepSlope, names.SLOPE, qos)
            self.sub_state = self.create_subscription(StepState, names.STATE, self.on_step, qos)
        self.published = 0
        self.max_jump = int(p['max_jump'])
        self.guard = online.StepIndexGuard(self.max_jump)
        self.ahead_steps = int(p['ahead_steps'])
        self.ahead_block = int(p['ahead_block'])
        self.ahead_end = 0  # slopes of steps [0, ahead_end) have been published ahead
        self.pub_ahead = None
        if self.ahead_steps > 0:
            from metastable_msgs.msg import SlopesAhead  # generated at set-up

            self._ahead_cls = SlopesAhead
            self.pub_ahead = self.create_publisher(SlopesAhead, names.SLOPES_AHEAD, qos)
            self._publish_ahead(0)
            self.sub_progress = self.create_subscription(
                StepInfo, names.PROGRESS, self.on_progress, qos
            )
        self.get_logger().info(
            f"terrain: {src}; lookahead noise {p['lookahead_noise_deg']:g} deg; "
            f'{self.lookahead_steps} slope(s) told per state'
        )

    def _declare(self):
        d = self.declare
        d(
            'mean_deg',
            0.0,
            'Mean of the slope distribution N(mean, sigma^2) [deg], positive uphill.',
            float_range=(-10.0, 10.0),
        )
        d(
            'sigma_deg',
            1.0,
            'Standard deviation of the slope distribution [deg]; 0 = constant slope.',
            float_range=(0.0, 10.0),
        )
        d(
            'seed',
            0,
            'Seed of the slope stream (child 0 of SeedSequence(seed); noise uses child 1).',
            int_range=(0, 2**31 - 1),
        )
        d(
            'discretisation',
            'pdf',
            "How N(mean, sigma^2) is put on S: 'pdf' (the chain's law) "
            "or 'cdf' (= a continuous draw snapped to the nearest slope of S).",
        )
        d(
            'slope_file',
            '',
            'Replay slopes [deg] from this file (text or .npy, members of S) '
            'instead of drawing them; empty = draw.',
        )
        d(
            'replay_loop',
            True,
            'Start the replayed sequence again when it is exhausted (else no '
            'slope is published for later steps and the walk stalls with a logged error).',
        )
        d(
            'lookahead_noise_deg',
            0.0,
            'Standard deviation of Gaussian noise added to the lookahead only [deg].',
            float_range=(0.0, 10.0),
        )
        d(
            'max_jump',
            100000,
            'Budget of step indices that may be skipped over in the whole '
            'run: a step whose index jumps beyond the largest one served counts its gap against '
            'it, and is rejected once the total would exceed this (corrupt or forged step ids '
            'must not make the node draw millions of slopes; metastable.online.StepIndexGuard). '
            'Slopes ahead are announced only beyond steps that were served or announced.',
            int_range=(1, 10**8),
        )
        d(
            'ahead_steps',
            512,
            'Publish the slopes of this many steps beyond the latest state on '
            'terrain/slopes_ahead (0 = none).',
            int_range=(0, 10**6),
        )
        d('ahead_block', 256, 'Steps per terrain/slopes_ahead message.', int_range=(1, 10**5))
        d(
            'echo_states',
            True,
            'Answer every pre-impact state with terrain/slope (the terrain round trip). False: '
            'no message per step; the slopes go out on terrain/slopes_ahead only (needs '
            'ahead_steps > 0), topped up from biped/progress.',
        )
        # no int_range: a value outside {1, 2} is refused by check_lookahead_steps in one line
        # naming the parameter (exit 2), not by rclpy's generic range exception
        d(
            'lookahead_steps',
            1,
            'Slopes the policy is told per state: 1 = the coming step\'s (gamma[n]); 2 = also '
            'the next step\'s (gamma[n+1], in terrain/slope next_lookahead), as a two-step '
            'policy table (format version 2) needs. Each with lookahead_noise_deg noise.',
        )
        d(
            'qos_depth',
            names.STEP_QOS_DEPTH,
            'History depth of the step-loop topics (reliable, transient local, keep last).',
            int_range=(10, 1_000_000),
        )

    def _publish_ahead(self, g: int) -> None:
        """Top up terrain/slopes_ahead until it covers the steps up to ``g + ahead_steps``."""
        while self.ahead_end < g + self.ahead_steps:
            first = self.ahead_end
            sl, la = [], []
            for i in range(first, first + self.ahead_block):
                try:
                    smp = self.stream.sample(i)
                except online.TerrainExhausted:
                    break
                sl.append(smp.slope_rad)
                la.append(smp.lookahead_rad)
            if not sl:
                self.ahead_steps = 0  # a replayed sequence is exhausted: nothing more to announce
                if not self.echo_states:  # else each echo of a later state says so
                    self._error(f'no slopes ahead beyond step {first - 1}: the replayed '
                                'sequence is exhausted (replay_loop is false)')
                return
            m = self._ahead_cls()
            m.header.frame_id = names.GROUND_FRAME
            m.first_step = first
            m.lookahead_steps = self.lookahead_steps
            m.slope = array.array('d', sl)
            m.lookahead = array.array('d', la)
            self.pub_ahead.publish(m)
            self.ahead_end = first + len(sl)

    def on_progress(self, msg) -> None:
        """Top up the slopes ahead from the simulator's step on biped/progress."""
        g = int(msg.global_step)
        if g > self.ahead_end:  # beyond what this node announced (it was restarted): catch up
            try:
                self.guard.check(g)
            except ValueError as exc:
                self._error(f'no slopes ahead for progress at step {g}: {exc}', msg.header)
                return
            self.guard.served(g)
        if self.ahead_steps > 0:
            self._publish_ahead(g)

    def on_step(self, msg) -> None:
        """Answer a pre-impact state with its step's stamped slope and lookahead [rad]."""
        g = int(msg.global_step)
        step_id = online.format_step_id(g, msg.walk, msg.walk_step)
        try:
            self.guard.check(g)
            smp = self.stream.sample(g)
            told = self.stream.lookaheads_rad(g, self.lookahead_steps)
        except (ValueError, online.TerrainExhausted) as exc:
            self._error(f'no slope for {step_id}: {exc}', msg.header)
            return
        sl = self._slope_cls(global_step=g, slope=smp.slope_rad, lookahead=smp.lookahead_rad,
                             next_lookahead=array.array('d', told[1:]))
        sl.header.stamp = msg.header.stamp
        sl.header.frame_id = names.GROUND_FRAME
        self.pub_slope.publish(sl)
        self.published += 1
        self.guard.served(g)
        if self.pub_ahead is not None and self.ahead_steps > 0:
            self._publish_ahead(g)


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM; returns the exit code (0, or 2 for bad parameters)."""
    return run_node(PROG, __doc__.strip().splitlines()[0], TerrainNode, args,
                    config_errors=(ValueError, ParameterException))


if __name__ == '__main__':
    sys.exit(main())
