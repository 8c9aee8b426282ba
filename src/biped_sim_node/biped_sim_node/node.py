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
biped_sim_node: the full-model step map of the five-link biped, one pre-impact state per step.

A thin adapter over :class:`metastable.online.SimulatorSession` (which calls
``metastable.step.step``). It waits until every expected peer is matched (and, with
``slopes_ahead``, until it holds the first step's slope, up to ``first_slope_wait_s`` more),
then publishes the first pre-impact state; for each state it waits for the true slope
(``terrain/slopes_ahead`` by step index, or ``terrain/slope``) and the controller
(``policy/choice``) carrying *that state's* header stamp, applies the step and publishes the
next state. Messages (all with the header of the state they belong to):

- ``biped/pre_impact_state`` (metastable_msgs/StepState): the step's ``global_step``, ``walk``
  and ``walk_step``, position = q1..q5 [rad], velocity = dq1..dq5 [rad/s]; header.stamp = sim
  time of the state (the step's join key), header.frame_id = ``base_link``;
- ``/clock`` (rosgraph_msgs/Clock): the sim time of each new state;
- ``biped/fall`` (diagnostic_msgs/DiagnosticArray): a step from that state failed; status
  message = the failure reason (``metastable.step.FAILURE_REASONS``);
- ``biped/walk_stats`` (diagnostic_msgs/DiagnosticArray): statistics of a walk when it ends; the
  last one of the run has value ``done`` = ``true``;
- ``biped/motion`` (metastable_msgs/StepMotion): the swing phase of every step taken, sampled at
  ``motion_rate_hz`` of sim time (URDF joint names, efforts = applied torques, planar base pose in
  odom, :mod:`metastable.robot`), header = the step's; one message per step;
- ``robot_description`` (std_msgs/String, transient local): the URDF generated from the model's
  parameters (:func:`metastable.robot.urdf_xml`);
- ``biped/progress`` (metastable_msgs/StepInfo, with ``slopes_ahead`` only): the step of the first
  state, of every ``progress_every_steps``-th and of a state whose slope is not announced yet,
  header = the state's. The terrain tops up ``terrain/slopes_ahead`` from it, without a message
  per step.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TransformStamped
from metastable import online
from metastable.viewer import robot
from metastable.online import names
from metastable_node_common import cdr
from metastable_node_common.loop import latched_qos, qos_profile, step_qos
from metastable_node_common.node import descriptor, LoopNode, stamp_key as _key
from metastable_node_common.runtime import run_node
from rclpy.exceptions import ParameterUninitializedException
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String

PROG = 'biped_sim_node'


def _kv(d: dict) -> list:
    return [
        KeyValue(key=str(k), value=str(v).lower() if isinstance(v, bool) else str(v))
        for k, v in d.items()
    ]


def model_config_from_text(text: str):
    """
    Return the ModelConfig of a JSON object of ``metastable.config.ModelConfig`` options.

    Parameters
    ----------
    text : str
        JSON object; ``''`` = ``DEFAULT_CONFIG``.

    Raises
    ------
    ValueError
        When the text is not a JSON object of valid options.

    """
    from metastable.config import DEFAULT_CONFIG, ModelConfig

    if not text:
        return DEFAULT_CONFIG
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f'model_config_json is not valid JSON: {exc}') from None
    if not isinstance(d, dict):
        raise ValueError('model_config_json must be a JSON object')
    return ModelConfig.from_dict(d)


class BipedSimNode(LoopNode):
    """The simulator of the step loop (see the module docstring); parameters: docs/ros.md."""

    def __init__(self, *, session_factory=None, **kwargs):
        """``session_factory(params) -> SimulatorSession`` replaces the real model (tests only)."""
        super().__init__(PROG, **kwargs)
        self._declare()
        gp = self.get_parameter
        self.expected_subscribers = int(gp('expected_state_subscribers').value)
        self.start_timeout = float(gp('start_timeout_s').value)
        self.stall_warn = float(gp('stall_warn_s').value)
        self.speculate = bool(gp('speculate').value)
        self.min_confidence = float(gp('speculate_min_confidence').value)
        self.motion_rate = float(gp('motion_rate_hz').value)
        self.live_viewer = bool(gp('live_viewer').value)
        self.slopes_ahead = bool(gp('slopes_ahead').value)
        self.first_slope_wait = float(gp('first_slope_wait_s').value)
        self.rtf = float(gp('real_time_factor').value)
        params = {
            n: gp(n).value
            for n in (
                'gait_controller',
                'gait_slope_deg',
                'model_config_json',
                'max_steps',
                'max_falls',
                'reset_on_fall',
                'speculate_policy_path',
            )
        }
        try:
            params['initial_state'] = gp('initial_state').value
        except ParameterUninitializedException:
            params['initial_state'] = None
        t0 = time.monotonic()
        if session_factory is not None:
            self.session = session_factory(params)
        else:
            self.session = self._make_session(params)
            self.get_logger().info(f'ready in {time.monotonic() - t0:.1f} s')
        # the choice guessed from a copy of the policy's table where the counts are unsure
        self._guess_from_policy = getattr(self.session, 'speculation_policy', None) is not None
        qos = step_qos(int(gp('qos_depth').value))
        # generated at set-up (scripts/build_interfaces.sh)
        from metastable_msgs.msg import PolicyChoice, StepSlope, StepState

        self.pub_state = self.create_publisher(StepState, names.STATE, qos)
        self.pub_clock = self.create_publisher(Clock, names.CLOCK, qos)
        self.pub_fall = self.create_publisher(DiagnosticArray, names.FALL, qos)
        self.pub_stats = self.create_publisher(DiagnosticArray, names.STATS, qos)
        self.config = getattr(self.session, 'config', None)
        self.pub_description = self.create_publisher(
            String, names.ROBOT_DESCRIPTION, latched_qos()
        )
        self.pub_description.publish(String(data=robot.urdf_xml(self.config)))
        self.pub_motion = None
        self.odometry = robot.Odometry(self.config)
        if self.motion_rate > 0:
            from metastable_msgs.msg import StepMotion  # generated at set-up

            self.pub_motion = self.create_publisher(StepMotion, names.MOTION, qos)
        self._paced = collections.deque()  # (due wall time [s], callable), in due order
        self._wall0 = None
        if self.live_viewer:
            from tf2_msgs.msg import TFMessage  # generated at set-up (build_interfaces.sh)

            self._tf_cls = TFMessage
            live = qos_profile('volatile')
            self.pub_joint_states = self.create_publisher(JointState, names.JOINT_STATES, live)
            self.pub_tf = self.create_publisher(TFMessage, names.TF, live)
            self.pub_tf_static = self.create_publisher(TFMessage, names.TF_STATIC, latched_qos())
            self.pub_tf_static.publish(self._tf_message(robot.static_transforms(self.config), 0))
        if self.rtf > 0:
            self._pace_timer = self.create_timer(0.002, self._pace)
        self._ahead: dict[int, float] = {}
        self._told: dict[int, float] = {}  # the policy's lookahead of coming steps [rad]
        self._told_steps = 1  # slopes the policy is told per state (SlopesAhead.lookahead_steps)
        self.progress_every = int(gp('progress_every_steps').value)
        self._next_progress = 0  # global step of the next state announced on biped/progress
        if self.slopes_ahead:  # the slope of every step is known before its state exists
            from metastable_msgs.msg import SlopesAhead, StepInfo

            self._progress_cls = StepInfo
            self.pub_progress = self.create_publisher(StepInfo, names.PROGRESS, qos)
            self.sub_slope = self.create_subscription(
                SlopesAhead, names.SLOPES_AHEAD, self.on_slopes_ahead, qos
            )
        else:
            self.sub_slope = self.create_subscription(
                StepSlope, names.SLOPE, self.on_slope, qos
            )
        # raw: the choice's CDR bytes, read by cdr (no rclpy message built for every step)
        self.sub_choice = self.create_subscription(
            PolicyChoice, names.CHOICE, self.on_choice, qos, raw=True
        )
        self._pending_key = None
        self._pending_id = ''
        self._slope = None
        self._choice = None
        self._since = time.monotonic()
        self._warned = False
        self.started = False
        self._matched_at = None  # when the peers were first matched (_first_slope_awaited)
        self._created = time.monotonic()
        self._timer = self.create_timer(0.01, self._wait_for_peers)
        if session_factory is None:  # while discovery runs: the first step costs like the rest
            self.get_logger().info(f'step map loaded in {self.session.warm_up():.2f} s')
            if self.pub_motion is not None:
                self.get_logger().info(f'motion sampler loaded in {robot.load_kernels():.2f} s')
            if self._guess_from_policy:
                self._load_speculation_policy()
        slope_topic = names.SLOPES_AHEAD if self.slopes_ahead else names.SLOPE
        self.get_logger().info(
            f'waiting for {self.expected_subscribers} subscribers of {names.STATE}, '
            f'and publishers of '
            f'{slope_topic}, {names.CHOICE}'
        )

    def _make_session(self, params: dict) -> online.SimulatorSession:
        config = model_config_from_text(params['model_config_json'])
        limits = dict(
            max_steps=params['max_steps'],
            max_falls=params['max_falls'],
            reset_on_fall=params['reset_on_fall'],
            trajectory=self.motion_rate > 0,
            trajectory_rate_hz=self.motion_rate,  # only the rows the motion's sampler takes
        )
        if params['speculate_policy_path'] and self.speculate and self.slopes_ahead:
            # the file is checked now (a bad path is a configuration error, exit 2); its
            # nearest-state index is built while discovery runs (_load_speculation_policy)
            limits['speculation_policy'] = online.PolicyAgent.from_file(
                params['speculate_policy_path'], build_index=False
            )
        if params['initial_state'] is not None and len(params['initial_state']) > 0:
            session = online.SimulatorSession(list(params['initial_state']), config, **limits)
            src = 'the given initial state'
        else:
            session = online.SimulatorSession.from_gait(
                params['gait_controller'], params['gait_slope_deg'], config, **limits
            )
            src = (
                f"the start state of controller {params['gait_controller']} for "
                f"{params['gait_slope_deg']:g} deg (metastable.gait.default_start_state)"
            )
        self.get_logger().info(f'walks start from {src} (model {config.model_hash()})')
        return session

    def _load_speculation_policy(self) -> None:
        """Build the speculation table's nearest-state index now, not at the first guess."""
        t0 = time.monotonic()
        agent = self.session.speculation_policy
        agent.decide(self.session.initial_state, 0.0, 0.0)
        self.get_logger().info(
            f'guesses the choice from {agent.path} where its counts are unsure '
            f'(index built in {time.monotonic() - t0:.2f} s)'
        )

    def _declare(self):
        d = self.declare
        self.declare_parameter(
            'initial_state',
            Parameter.Type.DOUBLE_ARRAY,
            descriptor(
                'Pre-impact state every walk starts from: q1..q5 [rad], dq1..dq5 [rad/s]. '
                'Unset or '
                'empty = the gait fixed point of gait_controller on gait_slope_deg.'
            ),
        )
        d(
            'gait_controller',
            1,
            'Controller (1 or 2) of the gait whose fixed point starts every '
            'walk (metastable.gait.default_start_state: the gait on gait_slope_deg, or the '
            "nearest valid one towards the controller's home slope).",
            int_range=(1, 2),
        )
        d('gait_slope_deg', 0.0, 'Slope of that gait [deg].', float_range=(-10.0, 10.0))
        d(
            'model_config_json',
            '',
            'Model options as a JSON object (metastable.config.ModelConfig '
            'fields); empty = DEFAULT_CONFIG.',
        )
        d(
            'max_steps',
            0,
            'Stop after this many successful steps in total (0 = no limit).',
            int_range=(0, 2**62),
        )
        d('max_falls', 0, 'Stop after this many falls (0 = no limit).', int_range=(0, 2**62))
        d(
            'reset_on_fall',
            True,
            'After a fall start a new walk from the initial state (else stop).',
        )
        d(
            'expected_state_subscribers',
            3,
            'Do not take step 1 before this many subscribers are matched on '
            'biped/pre_impact_state: the policy, the recorder and, when it answers every state '
            '(its echo_states), the terrain.',
            int_range=(0, 1000),
        )
        d(
            'start_timeout_s',
            0.0,
            'Give up (log an error, exit 1) if the peers are not matched '
            'within this time [s]; 0 = wait forever.',
            float_range=(0.0, 1e6),
        )
        d(
            'stall_warn_s',
            5.0,
            'Warn when the inputs of a step have not arrived within this time [s].',
            float_range=(0.0, 1e6),
        )
        d(
            'speculate',
            True,
            'When the slope arrives before the choice, compute the step for the '
            'likely controller while waiting (the step map is pure: a correct guess gives the '
            'identical result sooner, a wrong one is recomputed). The guess comes from the '
            'decisions so far on steps of the same slope (SimulatorSession.predict_controller).',
        )
        d(
            'speculate_min_confidence',
            0.75,
            "Guess only when the predicted controller's "
            'estimated probability is at least this (a wrong guess costs a whole extra step).',
            float_range=(0.5, 1.0),
        )
        d(
            'speculate_policy_path',
            '',
            'With speculate and slopes_ahead: a copy of the policy table the policy node decides '
            'from (metastable-walk passes the walk\'s own unless given --no-policy-guess). '
            'Where the counts of past decisions are less sure than speculate_min_confidence, '
            'the guess is that table\'s choice for the state and the lookaheads on '
            'terrain/slopes_ahead, which is the policy\'s own '
            'unless the policy node runs another table. Checked against the choice like every '
            "guess. '' = the counts only.",
        )
        d(
            'slopes_ahead',
            False,
            'Take the slope of each step from terrain/slopes_ahead '
            '(published ahead by terrain_node, keyed by step index) instead of waiting for '
            'terrain/slope of its state: no terrain round trip in the loop, and the step is '
            'computed for the predicted controller while the policy decides.',
        )
        d(
            'first_slope_wait_s',
            1.0,
            'With slopes_ahead: once the peers are matched, hold the first state back until its '
            "slope has arrived on terrain/slopes_ahead, for up to this long [s], then start "
            'without it. A state whose choice comes before its slope is not computed ahead; the '
            "terrain's first slopes arrive just after the match.",
            float_range=(0.0, 1e6),
        )
        d(
            'progress_every_steps',
            64,
            'With slopes_ahead: announce the step on biped/progress at the first state, every '
            'this many states and at a state whose slope has not been announced yet (the '
            "terrain's cue to publish more slopes ahead; it needs no message per step).",
            int_range=(1, 10**6),
        )
        d(
            'live_viewer',
            False,
            'Also publish every motion sample live: joint_states (URDF joint '
            'names), /tf and /tf_static (tf2_msgs, built at set-up), like robot_state_publisher. '
            '~2 publishes per sample: meant for walks paced with real_time_factor.',
        )
        d(
            'real_time_factor',
            0.0,
            'Pace the walk: sim time advances at this multiple of wall '
            'time (1 = real time; the next state waits for its sim time, the motion samples are '
            'published at theirs). 0 = as fast as possible.',
            float_range=(0.0, 1e6),
        )
        d(
            'motion_rate_hz',
            100.0,
            "Sample every step's swing phase at this rate of sim time "
            '[Hz] and publish it on biped/motion (joint states, torques, base pose); 0 = no '
            'motion.',
            float_range=(0.0, 10000.0),
        )
        d(
            'qos_depth',
            names.STEP_QOS_DEPTH,
            'History depth of the step-loop topics (reliable, transient local, keep last).',
            int_range=(10, 1_000_000),
        )

    # -- start -------------------------------------------------------------------------------
    def _wait_for_peers(self):
        if self.started:
            self._watchdog()
            return
        subs = self.pub_state.get_subscription_count()
        ok = (
            subs >= self.expected_subscribers
            and self.sub_slope.get_publisher_count() >= 1
            and self.sub_choice.get_publisher_count() >= 1
        )
        if not ok:
            if self.start_timeout and time.monotonic() - self._created > self.start_timeout:
                self.get_logger().error(
                    f'peers not matched within {self.start_timeout:g} s: '
                    f'{subs}/{self.expected_subscribers} state subscribers, '
                    f'{self.sub_slope.get_publisher_count()} slope and '
                    f'{self.sub_choice.get_publisher_count()} choice publishers'
                )
                raise SystemExit(1)
            return
        if self.slopes_ahead and self._first_slope_awaited():
            return
        self.started = True
        self._timer.cancel()
        self._timer = self.create_timer(0.5, self._watchdog)
        now = time.monotonic()
        held = (
            ''
            if self._matched_at is None
            else f', the first slope ahead {now - self._matched_at:.3f} s later'
        )
        matched = (self._matched_at or now) - self._created
        self.get_logger().info(f'peers matched after {matched:.2f} s{held}; walking')
        self._publish_state(self.session.current)

    def _first_slope_awaited(self) -> bool:
        """
        Return whether to hold the first state back until its slope ahead has arrived.

        The terrain publishes its first slopes ahead when it starts (transient local), and they
        reach the simulator just after the match. A state published before its slope is held
        can get its choice first, and then its step is not computed ahead: hold the first state
        back for up to ``first_slope_wait_s`` after the peers matched, then start without it (a
        terrain that does not publish ahead: the stall warning names the missing slope).
        """
        cur = self.session.current
        if cur is None or cur.global_step in self._ahead:
            return False
        now = time.monotonic()
        if self._matched_at is None:
            self._matched_at = now
        return now - self._matched_at < self.first_slope_wait

    def _watchdog(self):
        if self._pending_key is None or self._warned or not self.stall_warn:
            return
        waited = time.monotonic() - self._since
        if waited > self.stall_warn:
            self._warned = True
            missing = [
                n for n, v in (('slope', self._slope), ('choice', self._choice)) if v is None
            ]
            self.get_logger().warning(
                f'step {self._pending_id!r} has waited {waited:.1f} s '
                f"for its {' and '.join(missing)}"
            )

    # -- publishing --------------------------------------------------------------------------
    def _header(self, p: online.PreImpact):
        sec, ns = online.split_ns(p.sim_time_ns)
        h = JointState().header
        h.stamp = Time(sec=sec, nanosec=ns)
        h.frame_id = names.ROBOT_FRAME
        return h

    def _publish_state(self, p: online.PreImpact):
        """Publish a pre-impact state and its /clock (as CDR bytes: cdr.encode_step_state)."""
        self._pending_key = p.sim_time_ns
        self._slope = None
        self._choice = None
        self._since = time.monotonic()
        self._warned = False
        self._pending_id = online.format_step_id(p.global_step, p.walk, p.walk_step)
        self.pub_state.publish(
            cdr.encode_step_state(
                stamp_ns=p.sim_time_ns,
                frame_id=names.ROBOT_FRAME,
                global_step=p.global_step,
                walk=p.walk,
                walk_step=p.walk_step,
                position=p.state[:5],
                velocity=p.state[5:],
            )
        )
        self.pub_clock.publish(cdr.encode_clock(p.sim_time_ns))
        if self._wall0 is None:
            self._wall0 = time.monotonic()
            if self.rtf > 0:
                self._wall0 -= p.sim_time_ns * 1e-9 / self.rtf
        if self.slopes_ahead:
            s = self._ahead.pop(p.global_step, None)
            if s is None or p.global_step >= self._next_progress:
                self._publish_progress(p)
            if s is not None:
                self._got_slope(s)

    def _publish_progress(self, p: online.PreImpact) -> None:
        """Announce the step of state ``p`` on biped/progress (the terrain tops up from it)."""
        m = self._progress_cls(global_step=p.global_step, walk=p.walk, walk_step=p.walk_step)
        m.header = self._header(p)
        self.pub_progress.publish(m)
        self._next_progress = p.global_step + self.progress_every

    def on_slopes_ahead(self, msg) -> None:
        """Take the true slopes [rad] of coming steps, keyed by step index."""
        first = int(msg.first_step)
        pending = (
            None if self._pending_key is None or self._slope is not None else self.session.current
        )
        now = self.session.current.global_step if self.session.current is not None else 0
        for i, v in enumerate(msg.slope):
            g = first + i
            if g < now:
                continue
            try:
                self._ahead[g] = online.validate_slope_rad(v, 'true slope')
            except ValueError as exc:
                self._error(f'rejected slope ahead for step {g}: {exc}')
        if self._guess_from_policy:
            self._told_steps = int(msg.lookahead_steps)
            for i, v in enumerate(msg.lookahead):
                if first + i >= now and math.isfinite(v):  # policy_guess checks the range
                    self._told[first + i] = float(v)
        if pending is not None and pending.global_step in self._ahead:
            self._got_slope(self._ahead.pop(pending.global_step))
        elif not self.started and self._matched_at is not None:
            self._wait_for_peers()  # the first state's slope was awaited: start now

    def _publish_motion(self, out: online.StepOutcome):
        """
        Publish the swing phase of the step just taken, sampled (robot.step_motion).

        The samples are written straight into the message's CDR bytes
        (``cdr.step_motion_buffer``, ``robot.swing_samples_into``): no rclpy message is built and
        no array copied (~30 us a step against ~55 us for sampling, then encoding).
        """
        foot = self.odometry.impact(out.start.state)
        if out.failed:
            self.odometry.new_walk()
        p = out.start
        idx = robot.sample_indices(out.trajectory['t'], out.duration_s, self.motion_rate)
        buf, v = cdr.step_motion_buffer(
            stamp_ns=p.sim_time_ns,
            frame_id=names.ODOM_FRAME,
            global_step=p.global_step,
            walk=p.walk,
            walk_step=p.walk_step,
            stance_leg=robot.stance_leg(p.walk_step),
            slope_rad=out.slope_rad,
            controller=out.controller,
            fell=out.failed,
            stance_foot_xz=foot,
            joint_names=robot.JOINTS,
            n_samples=idx.size,
        )
        robot.swing_samples_into(
            out.trajectory, idx, p.walk_step, foot, self.config, v['sample_offset_ns'],
            v['position'], v['velocity'], v['effort'], v['base_pose'], v['base_rate'],
        )
        self.pub_motion.publish(bytes(buf))
        return robot.StepMotion(
            p.sim_time_ns + v['sample_offset_ns'], v['position'], v['velocity'], v['effort'],
            v['base_pose'], v['base_rate'], foot, p.walk_step,
        )

    def _publish_walk_stats(self, stats: online.WalkStats, header, done: bool):
        s = self.session
        arr = DiagnosticArray()
        arr.header = header
        level = DiagnosticStatus.WARN if stats.fell else DiagnosticStatus.OK
        how = f'fell ({stats.reason})' if stats.fell else 'ended'
        d = {
            'walk': stats.walk,
            'steps': stats.steps,
            'fell': stats.fell,
            'reason': stats.reason or '',
            'distance_m': repr(stats.distance_m),
            'sim_duration_s': repr(stats.sim_duration_s),
            'controller_1_steps': stats.controller_counts.get(1, 0),
            'controller_2_steps': stats.controller_counts.get(2, 0),
            'first_step': stats.first_global_step,
            'total_steps': s.total_steps,
            'total_falls': s.total_falls,
            'walks': len(s.walks),
            'prefetch_hits': s.prefetch_hits,
            'prefetch_misses': s.prefetch_misses,
            'done': done,
        }
        arr.status = [
            DiagnosticStatus(
                level=level,
                name='biped_sim_node: walk',
                hardware_id=PROG,
                message=f'walk {stats.walk} {how} after {stats.steps} steps',
                values=_kv(d),
            )
        ]
        self.pub_stats.publish(arr)
        if done:
            self.get_logger().info(
                f'run finished: {s.total_steps} steps, {s.total_falls} falls, {len(s.walks)} walks'
            )

    # -- inputs ------------------------------------------------------------------------------
    def _for_pending(self, header, what: str) -> bool:
        key = _key(header)
        if key == self._pending_key:
            return True
        if self._pending_key is None or key > self._pending_key:
            pending = (
                f'{self._pending_id}, stamp {self._pending_key} ns'
                if self._pending_key is not None
                else 'none'
            )
            self._error(
                f'{what} with stamp {key} ns does not belong to the step awaiting '
                f'inputs ({pending}); ignored',
                header,
            )
        return False  # older stamps: a late duplicate, silently ignored

    def on_slope(self, msg) -> None:
        """Take the stamped true slope [rad] of the pending step (terrain round trip)."""
        if not self._for_pending(msg.header, 'slope'):
            return
        try:
            s = online.validate_slope_rad(msg.slope, 'true slope')
        except ValueError as exc:
            self._error(f'rejected slope for {self._pending_id}: {exc}', msg.header)
            return
        self._got_slope(s)

    def _got_slope(self, s: float) -> None:
        self._slope = s
        g = self.session.current.global_step if self.session.current is not None else None
        told = self._told.pop(g, None)  # filled only with a speculation policy
        if self._choice is None and self.speculate:
            guess, p = self.session.predict_controller(self._slope)
            if p < self.min_confidence and told is not None:
                nxt = self._told.get(g + 1) if self._told_steps >= 2 else None
                c = self.session.policy_guess(told, nxt)
                if c is not None:
                    guess, p = c, 1.0
            if p >= self.min_confidence:
                self.session.prefetch(guess, self._slope)
        self._try_step()

    def on_choice(self, data: bytes) -> None:
        """Take the policy's controller for the pending step (the PolicyChoice's CDR bytes)."""
        try:
            msg = cdr.decode_policy_choice(data)
        except ValueError as exc:
            self._error(f'unreadable choice ({len(data)} bytes): {exc}; ignored')
            return
        if not self._for_pending(msg['header'], 'choice'):
            return
        try:
            self._choice = online.validate_controller(msg['controller'])
        except ValueError as exc:
            self._error(f'rejected choice for {self._pending_id}: {exc}', msg['header'])
            return
        self._try_step()

    def _try_step(self) -> None:
        if self._slope is None or self._choice is None:
            return
        self._pending_key = None
        out = self.session.apply(self._choice, self._slope)
        has_motion = self.pub_motion is not None and out.trajectory is not None
        if self.rtf > 0:  # paced: the samples at their sim times, then the next state at its own
            mo = self._publish_motion(out) if has_motion else None
            if mo is not None and self.live_viewer:
                for i in range(len(mo)):
                    self._paced.append(
                        (
                            self._wall_of(int(mo.stamp_ns[i])),
                            lambda i=i: self._publish_sample(mo, i, True),
                        )
                    )
            due = out.next.sim_time_ns if out.next is not None else self.session.sim_time_ns
            self._paced.append((self._wall_of(due), lambda: self._emit(out)))
            return
        self._emit(out)
        if has_motion:
            mo = self._publish_motion(out)  # after the next state: off the critical path
            if self.live_viewer:
                for i in range(len(mo)):  # unpaced: a burst; /clock stays with the states
                    self._publish_sample(mo, i, False)

    # -- pacing and live viewer topics -------------------------------------------------------
    def _wall_of(self, t_ns: int) -> float:
        return self._wall0 + t_ns * 1e-9 / self.rtf

    def _pace(self) -> None:
        now = time.monotonic()
        while self._paced and self._paced[0][0] <= now:
            self._paced.popleft()[1]()

    def _tf_message(self, transforms, t_ns: int):
        sec, ns = online.split_ns(t_ns)
        out = []
        for tr in transforms:
            t = TransformStamped()
            t.header.stamp = Time(sec=sec, nanosec=ns)
            t.header.frame_id = tr.parent
            t.child_frame_id = tr.child
            tl, rot = t.transform.translation, t.transform.rotation
            tl.x, tl.y, tl.z = tr.translation
            rot.x, rot.y, rot.z, rot.w = tr.rotation
            out.append(t)
        return self._tf_cls(transforms=out)

    def _publish_sample(self, mo, i: int, clock: bool) -> None:
        t = int(mo.stamp_ns[i])
        sec, ns = online.split_ns(t)
        js = JointState()
        js.header.stamp = Time(sec=sec, nanosec=ns)
        js.name = list(robot.JOINTS)
        js.position = mo.position[i].tolist()
        js.velocity = mo.velocity[i].tolist()
        js.effort = mo.effort[i].tolist()
        self.pub_joint_states.publish(js)
        self.pub_tf.publish(
            self._tf_message(robot.moving_transforms(mo.base[i], mo.position[i], self.config), t)
        )
        if clock:
            self.pub_clock.publish(Clock(clock=js.header.stamp))

    def _emit(self, out: online.StepOutcome) -> None:
        """Publish what follows a step: its fall, the walk's statistics, the next state."""
        reported = out.failed or out.walk_ended is not None or out.next is None
        header = self._header(out.start) if reported else None  # the step's, for the reports
        if out.failed:
            arr = DiagnosticArray()
            arr.header = header
            arr.status = [
                DiagnosticStatus(
                    level=DiagnosticStatus.ERROR,
                    name='biped_sim_node: fall',
                    hardware_id=PROG,
                    message=out.reason,
                    values=_kv(
                        {
                            'global_step': out.start.global_step,
                            'walk': out.start.walk,
                            'walk_step': out.start.walk_step,
                            'controller': out.controller,
                            'slope_rad': repr(out.slope_rad),
                            'duration_s': repr(out.duration_s),
                        }
                    ),
                )
            ]
            self.pub_fall.publish(arr)
        if out.walk_ended is not None:
            self._publish_walk_stats(out.walk_ended, header, done=self.session.finished)
        if out.next is not None:
            self._publish_state(out.next)
        elif out.walk_ended is None:  # finished on max_steps: report the walk in progress
            self._publish_walk_stats(self.session.walks[-1], header, done=True)


def main(args=None) -> int:
    """Run the node until SIGINT/SIGTERM; returns the exit code (2 for bad parameters)."""
    return run_node(
        PROG, __doc__.strip().splitlines()[0], BipedSimNode, args,
        config_errors=(ValueError, RuntimeError)
    )


if __name__ == '__main__':
    sys.exit(main())
