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
metastable-walk: run the closed loop (terrain, simulator, policy) and record it to MCAP.

Starts ``terrain_node``, ``switching_policy_node``, ``biped_sim_node`` and the recorder as separate
processes (``--single-process``: all in this one), each with host-only DDS on its own domain
(metastable_launch.dds) and PR_SET_PDEATHSIG so that none outlives the runner, even a SIGKILLed
one. The simulator waits for its peers (discovery) before the first step; the walk runs until
``--steps`` successful steps or ``--max-falls`` falls. Then everything is stopped in order (loop
nodes first, the recorder last once it holds every step), the recording is read back and a
summary printed: steps, falls, steps per second, controller usage, decision latency.

Only the run's own publishers count: every node writes its publisher GIDs into ``<out>/trust``
(metastable_node_common.provenance) and the recorder and this runner keep only their messages;
messages of any other publisher on the run's topics are recorded apart (``/_foreign/...``) and
counted in the summary as ``foreign_messages``.

Exit codes: 0 = finished or stopped by SIGINT/SIGTERM; 1 = a failed run (a node died, the
recording is incomplete, ``--timeout`` expired); 2 = bad arguments or environment (no policy table,
an unwritable ``--out``, a full disk), reported in one line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

STARTED_NS = time.time_ns()
"""Wall time [ns] the runner started (before its imports; the interpreter's own start not)."""

from metastable.online import names  # noqa: E402 - after STARTED_NS on purpose
from metastable_node_common import provenance, runtime  # noqa: E402

from . import dds, launch_file, topics as T  # noqa: E402
from .procs import cpu_plan, pdeathsig_preexec, pin_this_process, stop_process  # noqa: E402

LAUNCH = launch_file.load()
"""The run's processes, from launch/walk.launch.yaml (the file ``ros2 launch`` would run)."""
RECORDER_EXEC = "metastable-record"
RECORDER_NODE = next(n.name for n in LAUNCH.nodes if n.exec == RECORDER_EXEC)
LOOP_NODES = tuple(n.name for n in LAUNCH.nodes if n.exec != RECORDER_EXEC)
MAX_MOTION_RATE_HZ = 10000.0  # biped_sim_node's motion_rate_hz range


def process_key(node: launch_file.LaunchNode) -> str:
    """Return the key of a launched node in pids.json, the logs and the exit codes."""
    return "recorder" if node.exec == RECORDER_EXEC else node.name


STEP_INPUTS = {False: (names.SLOPE, names.CHOICE), True: (names.CHOICE,)}
"""Topics with one message per step that the recorder must hold before the run may end, by whether
the run uses slopes ahead: the round trip's stamped echo and the choice, or the choice alone (the
slopes ahead must then cover every step: ``Monitor.recorder_slopes_covered``)."""
RECORDER_NICE = 10  # the recorder only has to keep up on average (deep transient-local history)
RECORDER_GRACE_S = 60.0  # after the walk, how long the recorder may take to catch up
# longest wait of the supervising loop for its executor [s]: it then reads the recorder's status
# (published every 0.1 s) and polls the processes. At 0.02 s it used 2-4 % of a core all walk.
SUPERVISE_PERIOD_S = 0.05


class RunError(Exception):
    """
    A run that cannot go on, with the exit code the runner ends with.

    Parameters
    ----------
    msg : str
        One line for stderr.
    code : int
        Exit code: 2 bad arguments or environment (default), 1 a failed run.

    """

    def __init__(self, msg, code=2):
        super().__init__(msg)
        self.code = code


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


def build_parser():
    """
    Return the argument parser of ``metastable-walk`` (one-line errors, exit status 2).

    Returns
    -------
    metastable.cli.OneLineParser
        Every option with its unit and default (``--help`` shows them).

    """
    from metastable.cli import OneLineParser  # a bad argument is one line and exit status 2

    ap = OneLineParser(
        prog="metastable-walk",
        description=__doc__.strip().split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument(
        "--steps",
        type=int,
        default=1000,
        help="stop after this many successful steps (0 = no limit)",
    )
    ap.add_argument(
        "--max-falls", type=int, default=100, help="stop after this many falls (0 = no limit)"
    )
    ap.add_argument(
        "--no-reset-on-fall", action="store_true", help="end the run at the first fall"
    )
    ap.add_argument(
        "--policy",
        default=None,
        help="policy table (.npz); default: $METASTABLE_POLICY, else ./policies/default.npz",
    )
    ap.add_argument(
        "--mean-deg",
        type=float,
        default=None,
        help="terrain mean [deg] (default: the table's mean_deg, else 0)",
    )
    ap.add_argument(
        "--sigma-deg",
        type=float,
        default=None,
        help="terrain standard deviation [deg] (default: the table's sigma_deg, else 1)",
    )
    ap.add_argument("--discretisation", choices=("pdf", "cdf"), default="pdf")
    ap.add_argument("--seed", type=int, default=0, help="terrain seed")
    ap.add_argument(
        "--slope-file", default="", help="replay these slopes [deg] instead of drawing them"
    )
    ap.add_argument(
        "--lookahead-noise-deg",
        type=float,
        default=0.0,
        help="Gaussian noise on the policy's lookahead only [deg]",
    )
    ap.add_argument(
        "--lookahead-steps",
        type=int,
        default=None,
        help="slopes the terrain tells the policy per state: 1 (gamma[n]) or 2 (also gamma[n+1]); "
        "default: what the table needs (2 for a two-step table, format version 2, else 1)",
    )
    ap.add_argument(
        "--gait-controller",
        type=int,
        choices=(1, 2),
        default=1,
        help="walks start from this controller's gait (metastable.gait.default_start_state)",
    )
    ap.add_argument(
        "--gait-slope-deg",
        type=float,
        default=0.0,
        help="slope of that gait [deg] (the nearest valid gait towards the controller's home "
        "slope "
        "if it is invalid there)",
    )
    ap.add_argument(
        "--model-config",
        default="table",
        help="'table' (the model the policy table was built for, else the default), "
        "'default', or a JSON file of ModelConfig options",
    )
    ap.add_argument(
        "--no-speculate",
        action="store_true",
        help="the simulator waits for the choice before computing the step (no guess)",
    )
    ap.add_argument(
        "--no-policy-guess",
        action="store_true",
        help="the simulator guesses the controller from its counts of past decisions only, "
        "without a copy of the policy table for the steps they are unsure of (by default it "
        "gets the walk's table: biped_sim_node speculate_policy_path; docs/ros.md)",
    )
    ap.add_argument(
        "--no-slopes-ahead",
        action="store_true",
        help="the simulator and the policy wait for the terrain's reply to every state "
        "(terrain/slope, terrain/lookahead) instead of reading terrain/slopes_ahead",
    )
    ap.add_argument(
        "--real-time-factor",
        type=float,
        default=0.0,
        help="pace the walk: sim time runs at this multiple of wall time (1 = real time; "
        "0 = as fast "
        "as possible)",
    )
    ap.add_argument(
        "--live-viewer",
        action="store_true",
        help="the simulator also publishes joint_states, /tf and /tf_static live (with "
        "--real-time-factor: at the samples' sim times), for RViz/Foxglove watching the run",
    )
    ap.add_argument(
        "--motion-rate",
        type=float,
        default=100.0,
        help="sample each step's swing phase at this rate of sim time [Hz] for /biped/motion "
        "and the "
        "recording's /joint_states and /tf (0 = none)",
    )
    ap.add_argument(
        "--far-factor", type=float, default=1.0, help="far-from-mesh threshold in units of d_max"
    )
    ap.add_argument(
        "--out",
        default=None,
        help="run folder (default runs/walk-<time>-<pid>); the bag is <out>/bag",
    )
    ap.add_argument(
        "--domain-id",
        type=int,
        default=None,
        help="ROS_DOMAIN_ID (0..101; default: $ROS_DOMAIN_ID if set, else derived from the pid)",
    )
    ap.add_argument(
        "--namespace",
        default=None,
        help="ROS namespace of the run's nodes and topics (default /walk_<pid>: runs sharing a "
        "domain stay apart; '/' = the root namespace)",
    )
    ap.add_argument("--single-process", action="store_true", help="run all nodes in this process")
    ap.add_argument(
        "--pin-cpus",
        action="store_true",
        help="give the simulator a CPU of its own and pin the policy, the terrain, the recorder "
        "and this runner to the others (needs two CPUs; not with --single-process; what it "
        "changed on a 2-core machine: docs/ros.md, Performance)",
    )
    ap.add_argument("--executor", choices=("events", "single"), default="events")
    ap.add_argument(
        "--timeout", type=float, default=0.0, help="give up after this many seconds (0 = never)"
    )
    ap.add_argument(
        "--discovery-timeout", type=float, default=60.0, help="seconds allowed for discovery"
    )
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    return ap


def resolve_config(a) -> dict:
    """
    Check the arguments and the policy table; return every node's parameters.

    Everything is checked before any process starts: ranges of the arguments, the table (it must
    load), the model configuration and a replayed slope file. Terrain mean and sigma default to the
    table's ``mean_deg``/``sigma_deg``; ``--model-config table`` takes the model the table was
    built for.

    Parameters
    ----------
    a : argparse.Namespace
        Parsed arguments of :func:`build_parser`.

    Returns
    -------
    dict
        ``{node name: {parameter: value}}`` for ``terrain_node``, ``switching_policy_node`` and
        ``biped_sim_node`` (slopes in degrees, times in seconds, rates in Hz, as the nodes
        declare them).

    Raises
    ------
    RunError
        Code 2, one line: an argument out of range, no or an unusable table, a bad model file.

    """
    from metastable import online

    if a.steps < 0 or a.max_falls < 0:
        raise RunError("--steps and --max-falls must be >= 0")
    if not (math.isfinite(a.real_time_factor) and 0 <= a.real_time_factor <= 1e6):
        raise RunError(f"--real-time-factor must be within [0, 1e6], got {a.real_time_factor:g}")
    if not (math.isfinite(a.motion_rate) and 0 <= a.motion_rate <= MAX_MOTION_RATE_HZ):
        raise RunError(
            f"--motion-rate must be within [0, {MAX_MOTION_RATE_HZ:g}] Hz, got {a.motion_rate:g}"
        )
    if a.steps == 0 and a.max_falls == 0 and not a.no_reset_on_fall:
        raise RunError("the run needs an end: --steps, --max-falls or --no-reset-on-fall")
    if not -10.0 <= a.gait_slope_deg <= 10.0 or not math.isfinite(a.gait_slope_deg):
        raise RunError(f"--gait-slope-deg must be within [-10, 10], got {a.gait_slope_deg:g}")
    for name in (
        "mean_deg",
        "sigma_deg",
        "lookahead_noise_deg",
        "far_factor",
        "timeout",
        "discovery_timeout",
    ):
        v = getattr(a, name)
        if v is not None and not math.isfinite(v):
            raise RunError(f"--{name.replace('_', '-')} must be a finite number, got {v}")
    if a.mean_deg is not None and not -10.0 <= a.mean_deg <= 10.0:
        raise RunError(f"--mean-deg must be within [-10, 10], got {a.mean_deg:g}")
    if a.sigma_deg is not None and not 0.0 <= a.sigma_deg <= 10.0:
        raise RunError(f"--sigma-deg must be within [0, 10], got {a.sigma_deg:g}")
    if not 0.0 <= a.lookahead_noise_deg <= 10.0:
        raise RunError(
            f"--lookahead-noise-deg must be within [0, 10], got {a.lookahead_noise_deg:g}"
        )
    if not a.far_factor > 0 or a.timeout < 0 or not a.discovery_timeout > 0:
        raise RunError("--far-factor and --discovery-timeout must be > 0, --timeout >= 0")
    if not 0 <= a.seed <= 2**31 - 1:
        raise RunError(f"--seed must be within [0, 2^31 - 1], got {a.seed}")
    try:
        policy = Path(a.policy) if a.policy else online.default_policy_path()
    except FileNotFoundError as exc:
        raise RunError(str(exc)) from None
    if not policy.is_file():
        raise RunError(f"policy table {policy} does not exist")
    try:
        # checked and read for its metadata; the policy node builds the lookup index
        agent = online.PolicyAgent.from_file(policy, far_factor=a.far_factor, build_index=False)
    except (ValueError, OSError) as exc:
        raise RunError(str(exc)) from None
    told = agent.lookahead_steps
    if a.lookahead_steps is not None:
        try:
            told = online.check_lookahead_steps(a.lookahead_steps, "--lookahead-steps")
        except ValueError as exc:
            raise RunError(str(exc)) from None
        if told < agent.lookahead_steps:
            raise RunError(
                f"policy table {policy} is a two-step table (format version 2): the policy "
                "needs two slopes per state; drop --lookahead-steps 1 (or give a one-step table)"
            )
    meta = agent.metadata
    try:
        mean = a.mean_deg if a.mean_deg is not None else float(meta.get("mean_deg", 0.0) or 0.0)
        sigma = (
            a.sigma_deg if a.sigma_deg is not None else float(meta.get("sigma_deg", 1.0) or 1.0)
        )
    except (TypeError, ValueError):
        raise RunError(
            f"policy table {policy}: mean_deg/sigma_deg in its metadata are not numbers; "
            "give --mean-deg and --sigma-deg"
        ) from None
    if not (
        math.isfinite(mean) and -10 <= mean <= 10 and math.isfinite(sigma) and 0 <= sigma <= 10
    ):
        raise RunError(f"terrain N({mean:g}, {sigma:g}^2) deg is outside [-10, 10] x [0, 10]")
    if a.model_config == "table":
        mc = meta.get("model_config")
        model_json = json.dumps(mc, sort_keys=True) if isinstance(mc, dict) else ""
        if model_json:
            from metastable.config import ModelConfig

            try:
                ModelConfig.from_dict(mc)
            except (TypeError, ValueError) as exc:
                raise RunError(
                    f"the policy table's model_config is not usable here: {exc} "
                    "(use --model-config default or a JSON file)"
                ) from None
    elif a.model_config == "default":
        model_json = ""
    else:
        from metastable.config import ModelConfig
        from metastable.io.safeio import PathError, check_input_file

        try:
            check_input_file(a.model_config, "--model-config file")
            model_json = json.dumps(
                ModelConfig.from_file(a.model_config).to_dict(), sort_keys=True
            )
        except UnicodeDecodeError:
            raise RunError(
                f"--model-config file {a.model_config} is not text (not UTF-8 JSON)"
            ) from None
        except (PathError, ValueError, TypeError) as exc:
            raise RunError(str(exc)) from None
    if a.slope_file:
        try:
            online.load_slope_file(a.slope_file)
        except ValueError as exc:
            raise RunError(str(exc)) from None
    try:
        online.TerrainStream(
            mean,
            sigma,
            a.seed,
            lookahead_noise_deg=a.lookahead_noise_deg,
            discretisation=a.discretisation,
        )
    except ValueError as exc:
        raise RunError(str(exc)) from None
    return {
        "terrain_node": {
            "mean_deg": float(mean),
            "sigma_deg": float(sigma),
            "seed": int(a.seed),
            "discretisation": a.discretisation,
            "slope_file": str(Path(a.slope_file).resolve()) if a.slope_file else "",
            "lookahead_noise_deg": float(a.lookahead_noise_deg),
            "qos_depth": T.STEP_QOS_DEPTH,
            "ahead_steps": 0 if a.no_slopes_ahead else 512,
            "echo_states": bool(a.no_slopes_ahead),
            "lookahead_steps": int(told),
        },
        "switching_policy_node": {
            "policy_path": str(policy.resolve()),
            "far_factor": float(a.far_factor),
            "qos_depth": T.STEP_QOS_DEPTH,
            "slopes_ahead": not a.no_slopes_ahead,
        },
        "biped_sim_node": {
            "gait_controller": int(a.gait_controller),
            "gait_slope_deg": float(a.gait_slope_deg),
            "model_config_json": model_json,
            "max_steps": int(a.steps),
            "max_falls": int(a.max_falls),
            "reset_on_fall": not a.no_reset_on_fall,
            # the policy and the recorder, and the terrain when it echoes every state
            "expected_state_subscribers": 3 if a.no_slopes_ahead else 2,
            "start_timeout_s": float(a.discovery_timeout),
            "speculate": not a.no_speculate,
            # a copy of the policy's table, for the guesses the counts are unsure of
            "speculate_policy_path": "" if a.no_policy_guess else str(policy.resolve()),
            "motion_rate_hz": float(a.motion_rate),
            "slopes_ahead": not a.no_slopes_ahead,
            "live_viewer": bool(a.live_viewer),
            "real_time_factor": float(a.real_time_factor),
            "qos_depth": T.STEP_QOS_DEPTH,
        },
    }


def recording_custom_data(params: dict) -> dict:
    """
    Return the custom_data of the bag: the walk's model and every node's parameters.

    The model the walk used (every ModelConfig field) and all node parameters, as JSON strings, so
    that the recording alone can be re-simulated.

    Parameters
    ----------
    params : dict
        The node parameters of :func:`resolve_config`.

    Returns
    -------
    dict
        ``{"model_config": json, "params": json}``.

    """
    from metastable.config import DEFAULT_CONFIG, ModelConfig

    mj = params["biped_sim_node"].get("model_config_json", "")
    config = ModelConfig.from_dict(json.loads(mj)) if mj else DEFAULT_CONFIG
    return {
        "model_config": json.dumps(config.to_dict(), sort_keys=True),
        "params": json.dumps(params, sort_keys=True),
    }


LAUNCH_DEFAULTS_ARGS = ("--mean-deg", "0", "--sigma-deg", "1", "--model-config", "default")
"""The runner's arguments behind config/walk_params.yaml (terrain and model not from a table)."""


def launch_default_params() -> dict:
    """
    Return the parameters file ``ros2 launch`` uses by default (config/walk_params.yaml).

    What ``metastable-walk`` gives the nodes with its default arguments, on N(0, 1) deg terrain
    and the default model, with ``policy_path`` = '' (the policy node's default table: see
    ``metastable.online.default_policy_path``). Keys are ``/**/<node>``, for any namespace.
    Needs a readable default table (the runner checks it).
    """
    params = resolve_config(build_parser().parse_args(list(LAUNCH_DEFAULTS_ARGS)))
    params["switching_policy_node"]["policy_path"] = ""
    params["biped_sim_node"]["speculate_policy_path"] = ""  # no machine's path in a shipped file
    return {f"/**/{node}": {"ros__parameters": p} for node, p in params.items()}


LAUNCH_DEFAULTS_HEADER = """\
# Default parameters of walk.launch.yaml: what metastable-walk gives the nodes with its default
# arguments on N(0, 1) deg terrain and the default model (runner.launch_default_params; a test
# keeps the two equal: regenerate with runner.write_launch_defaults()). policy_path '' =
# $METASTABLE_POLICY or ./policies/default.npz. model_config_json '' = the default model: give
# the one the table was built for (metastable-walk --model-config table does) or use a run's
# params.yaml. speculate_policy_path '' = the simulator guesses from its counts only; set it to
# the policy's table to guess from that where the counts are unsure, as metastable-walk does
# (it passes the walk's own table).
"""


def write_launch_defaults(path=None) -> Path:
    """Write :func:`launch_default_params` to config/walk_params.yaml (or ``path``)."""
    import yaml

    default = launch_file.LAUNCH_FILE.parents[1] / "config" / "walk_params.yaml"
    path = Path(path) if path else default
    doc = yaml.safe_dump(launch_default_params(), sort_keys=True, default_flow_style=False)
    path.write_text(LAUNCH_DEFAULTS_HEADER + doc)
    return path


def write_params_yaml(params: dict, path: Path, namespace: str = "") -> Path:
    """
    Write a ROS 2 parameters file of every node's parameters; return its path.

    Keys are the fully qualified node names (``<namespace>/<node>``); JSON is valid YAML and keeps
    strings strings (``model_config_json``).

    Parameters
    ----------
    params : dict
        ``{node: {parameter: value}}`` (:func:`resolve_config`).
    path : pathlib.Path
        File to write.
    namespace : str
        The run's namespace ('' for the root).

    Returns
    -------
    pathlib.Path

    """
    doc = {f"{namespace}/{node}": {"ros__parameters": p} for node, p in params.items()}
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------


class Monitor:
    """
    The runner's own node: watches walk statistics and the recorder's counts.

    Both are taken with their publisher GIDs (``provenance.GidTap``); only messages of the run's
    own publishers count (a forged "done" must not end the run), the others are counted in
    :attr:`foreign`.

    Attributes
    ----------
    done : dict or None
        Values of the walk statistics that said ``done`` (the run is over).
    recorder_counts : dict
        Messages the recorder holds per topic (absolute names of the run), from its status.
    recorder_seen : bool
        Whether a status of the run's own recorder has arrived.
    recorder_slopes_covered : int
        Steps [0, n) whose slope the recorder holds on terrain/slopes_ahead, from its status.
    foreign : int
        Status messages of other publishers, ignored.

    """

    def __init__(self, namespace: str = "", context=None, trust=None, slopes_ahead: bool = True):
        """
        Create the monitor node of the run in ``namespace``.

        ``trust``: the run's own publishers (provenance.TrustList); walk statistics and recorder
        counts of any other publisher are ignored (a forged "done" must not end the run).
        ``slopes_ahead``: the run's slopes go out on terrain/slopes_ahead only (no terrain echo
        of each state); else the terrain answers every state on terrain/slope.
        """
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        self.ns = T.validate_namespace(namespace)
        self.node = rclpy.create_node(f"metastable_walk_{os.getpid()}", context=context)
        self.trust = trust if trust is not None else provenance.TrustList()
        self.foreign = 0
        self.done = None
        self.walks = 0
        self.recorder_counts = {}
        self.recorder_slopes_covered = 0
        self.slopes_ahead = bool(slopes_ahead)
        self.step_inputs = STEP_INPUTS[self.slopes_ahead]
        self.recorder_seen = False  # a status of the run's own recorder has arrived
        self.recorder_closed = False
        self.state_topic = T.resolve(names.STATE, self.ns)
        self.stats_topic = T.resolve(names.STATS, self.ns)
        # taken with their publisher GIDs by poll(), never by the executor (provenance.GidTap)
        self._tap = provenance.GidTap()
        self._tap_node = rclpy.create_node(f"metastable_walk_{os.getpid()}_tap", context=context)
        self._subs = [
            (
                self._tap_node.create_subscription(
                    DiagnosticArray,
                    self.stats_topic,
                    lambda _m: None,
                    T.qos_profile("step"),
                    raw=True,
                ),
                self._on_stats,
            ),
            (
                self._tap_node.create_subscription(
                    DiagnosticArray,
                    T.resolve(T.RECORDER_STATUS, self.ns),
                    lambda _m: None,
                    T.qos_profile("diagnostics"),
                    raw=True,
                ),
                self._on_recorder,
            ),
        ]

    def poll(self) -> None:
        """Handle the waiting messages of the run's own publishers (others are counted only)."""
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message

        for sub, handler in self._subs:
            for data, _, gid in self._tap.take(sub):
                if self.trust.trusted(gid) is not True:
                    self.foreign += 1
                    continue
                try:
                    msg = deserialize_message(data, DiagnosticArray)
                except Exception:  # noqa: BLE001 - bytes that are not the type
                    self.foreign += 1
                    continue
                handler(msg)

    def close(self) -> None:
        """Destroy the monitor's tap node and free its buffer."""
        self._tap_node.destroy_node()
        self._tap.close()

    def _on_stats(self, msg):
        for st in msg.status:
            kv = {v.key: v.value for v in st.values}
            self.walks += 1
            if kv.get("done") == "true":
                self.done = kv

    def _on_recorder(self, msg):
        self.recorder_seen = True
        for st in msg.status:
            kv = {v.key: v.value for v in st.values}
            self.recorder_counts = {
                k: int(v) for k, v in kv.items() if k.startswith("/") and v.isdigit()
            }
            self.recorder_closed = kv.get("closed") == "true"
            covered = kv.get("slopes_ahead_covered", "0")
            self.recorder_slopes_covered = int(covered) if covered.isdigit() else 0

    def decisions_done(self) -> int | None:
        """Return the run's decisions (steps + falls) once it is done, else None."""
        if self.done is None:
            return None
        try:
            return int(self.done["total_steps"]) + int(self.done["total_falls"])
        except (KeyError, ValueError):
            return None

    def recorder_has(self, n: int) -> bool:
        """
        Return whether the recorder holds ``n`` states with their inputs and the walk statistics.

        With slopes ahead the inputs are the choices, and the slopes of steps [0, n) on
        terrain/slopes_ahead (the recorder's ``slopes_ahead_covered``).

        Parameters
        ----------
        n : int
            Decisions of the run (:meth:`decisions_done`).

        """
        c = self.recorder_counts
        loop = [T.resolve(t, self.ns) for t in (names.STATE, *self.step_inputs)]
        slopes = not self.slopes_ahead or self.recorder_slopes_covered >= n
        return (bool(c) and all(c.get(t, 0) >= n for t in loop) and slopes
                and c.get(self.stats_topic, 0) >= 1)

    def recorder_lags(self) -> bool:
        """
        Return whether the recorder lacks inputs of states it holds.

        The recorder holds states whose inputs (slopes, choice) it lacks, beyond the step in
        flight: it has not (yet) matched the terrain's or the policy's publishers, or it still
        holds their messages until it knows who published them. Before any status of the run's
        own recorder has arrived nothing is known, and that counts as lagging too: a walk stopped
        in its first seconds must not stop the terrain and the policy on the strength of counts
        the runner has not seen.
        """
        if not self.recorder_seen:
            return True
        c = self.recorder_counts
        n = c.get(self.state_topic, 0)
        inputs = [T.resolve(t, self.ns) for t in self.step_inputs]
        slopes = self.slopes_ahead and self.recorder_slopes_covered < n - 1
        return n > 1 and (slopes or any(c.get(t, 0) < n - 1 for t in inputs))


def _say(a, text):
    if not a.quiet:
        print(f"[metastable-walk] {text}", flush=True)


def run(a) -> int:
    """
    Run one walk: start the nodes, supervise, stop them in order, report; return the exit code.

    Parameters
    ----------
    a : argparse.Namespace
        Parsed arguments of :func:`build_parser`.

    Returns
    -------
    int
        0 finished or stopped by SIGINT/SIGTERM; 1 a failed run (a node died, the recording is
        incomplete, ``--timeout``); 2 bad arguments or environment (one line on stderr).

    """
    try:
        params = resolve_config(a)
    except RunError as exc:
        print(f"metastable-walk: error: {exc}", file=sys.stderr)
        return exc.code
    out = (
        Path(a.out)
        if a.out
        else Path("runs") / f"walk-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    )
    bag = out / "bag"
    if bag.exists():
        print(f"metastable-walk: error: {bag} exists already", file=sys.stderr)
        return 2
    logs = out / "logs"
    trust_dir = out / "trust"
    from metastable.io.safeio import PathError, check_output_dir, os_error_line

    try:
        check_output_dir(out, "--out folder")
        logs.mkdir(exist_ok=True)
        trust_dir.mkdir(exist_ok=True)
        for old in trust_dir.glob("*.json"):  # a previous attempt's files are not this run's
            old.unlink()
    except (PathError, OSError) as exc:
        msg = str(exc) if isinstance(exc, PathError) else os_error_line(exc)
        print(f"metastable-walk: error: {msg}", file=sys.stderr)
        return 2
    try:
        if a.domain_id is not None:
            domain = dds.validate_domain_id(a.domain_id)
        elif os.environ.get("ROS_DOMAIN_ID", "").strip():
            domain = dds.validate_domain_id(os.environ["ROS_DOMAIN_ID"])
        else:
            domain = dds.domain_id_for()
    except ValueError as exc:
        print(f"metastable-walk: error: {exc}", file=sys.stderr)
        return 2
    try:
        ns = T.validate_namespace(f"/walk_{os.getpid()}" if a.namespace is None else a.namespace)
    except ValueError as exc:
        print(f"metastable-walk: error: {exc}", file=sys.stderr)
        return 2
    env = dds.dds_env(domain, logs / "ros")
    env[provenance.TRUST_ENV] = str(trust_dir)
    dds.apply_dds_env(domain, logs / "ros")
    try:
        params_file = write_params_yaml(params, out / "params.yaml", ns)
    except OSError as exc:
        print(f"metastable-walk: error: {os_error_line(exc)}", file=sys.stderr)
        return 2
    dds.clean_dead_shm()  # what SIGKILLed runs left in /dev/shm (issue 12)
    janitor = dds.ShmJanitor()
    stop = {"sig": None}

    def on_signal(signum, _frame):
        stop["sig"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    import rclpy

    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO, domain_id=domain)
    procs: dict[str, subprocess.Popen] = {}
    inproc = []
    monitor = ex = None
    pinning = None
    rc = 0
    exit_codes: dict = {}
    t_start = time.monotonic()
    try:
        trust = (
            provenance.TrustList(checked=True)
            if a.single_process  # filled in by _start_in_process
            else provenance.TrustList(trust_dir, (*LOOP_NODES, RECORDER_NODE))
        )
        monitor = Monitor(ns, trust=trust, slopes_ahead=not a.no_slopes_ahead)
        from rclpy.experimental import EventsExecutor
        from rclpy.executors import SingleThreadedExecutor

        ex = EventsExecutor() if a.executor == "events" else SingleThreadedExecutor()
        ex.add_node(monitor.node)
        _say(
            a,
            f"domain {domain}, namespace {ns or '/'}, "
            f"policy {params['switching_policy_node']['policy_path']} "
            f"({params['terrain_node']['lookahead_steps']} slope(s) told per state), "
            f"out {out}",
        )
        if a.single_process:
            if a.pin_cpus:
                _say(a, "--pin-cpus: all nodes run in this process; not pinned")
            inproc = _start_in_process(params, bag, a, ex, ns, trust, monitor)
        else:
            if a.pin_cpus:
                pinning = _pin(a)
            procs = _start_processes(
                params_file,
                bag,
                env,
                logs,
                a,
                ns,
                trust_dir,
                recording_custom_data(params),
                pinning=pinning,
            )
        (out / "pids.json").write_text(
            json.dumps(
                {
                    "runner": os.getpid(),
                    "domain_id": domain,
                    "namespace": ns,
                    **{n: p.pid for n, p in procs.items()},
                }
            )
            + "\n"
        )
        rc = _supervise(a, ex, monitor, procs, stop, t_start)
    except RunError as exc:
        print(f"metastable-walk: error: {exc}", file=sys.stderr)
        rc = exc.code
    except OSError as exc:  # e.g. the disk filled up while writing pids.json
        print(f"metastable-walk: error: {os_error_line(exc)}", file=sys.stderr)
        rc = 2
    except Exception as exc:  # noqa: BLE001 - e.g. a node's callback failing in --single-process
        if os.environ.get("METASTABLE_TRACEBACK"):
            import traceback

            traceback.print_exc()
        print(f"metastable-walk: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        rc = 1
    finally:
        codes = _stop_all(
            procs,
            inproc,
            settle=lambda: _settle(ex, monitor) if monitor is not None else None,
            executor=ex,
        )
        exit_codes.update(codes)
        for failed, line in stop_verdicts(codes, logs):
            if not failed:
                print(line, file=sys.stderr)
            elif rc == 0 and stop["sig"] is None:
                print(line, file=sys.stderr)
                rc = 1
        runtime.close_executor(ex)  # while its nodes and the context are alive
        ex = None
        if monitor is not None:
            monitor.close()
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)
        janitor.clean(exiting=True)
    return _report(
        a,
        out,
        bag,
        rc,
        stop,
        time.monotonic() - t_start,
        exit_codes,
        foreign_status=monitor.foreign if monitor is not None else 0,
        pinning=pinning,
    )


def _cpus_of(key: str, pinning):
    """Return the CPUs of process ``key`` under ``pinning`` (from :func:`_pin`), or None."""
    if not pinning:
        return None
    return frozenset(pinning["biped_sim_node" if key == "biped_sim_node" else "others"])


def _start_processes(
    params_file, bag, env, logs, a, ns, trust_dir, custom=None, pinning=None
) -> dict:
    """
    Start the launch file's nodes as processes, in its order; return them by process key.

    Each runs ``python -m <module of its executable>`` with the launch file's arguments and
    ROS arguments (namespace, ``params_file``, remappings), output to ``logs/<key>.log``,
    PR_SET_PDEATHSIG and its own process group. The recorder also gets the run's trust folder
    and the recording's custom data, and lowers its main thread's priority by ``RECORDER_NICE``
    once it is subscribed. ``pinning`` (``--pin-cpus``, :func:`_pin`) sets each process's CPUs
    before it execs.
    """
    procs = {}
    values = {"namespace": ns, "bag": str(bag), "executor": a.executor,
              "params_file": str(params_file)}
    for node in LAUNCH.nodes:
        key = process_key(node)
        args = [sys.executable, "-m", node.module, *node.argv(values)]
        if key == "recorder":
            args += ["--qos-depth", str(T.STEP_QOS_DEPTH), "--trust-dir", str(trust_dir),
                     "--expect", ",".join(LOOP_NODES), "--nice", str(RECORDER_NICE)]
            for k, v in (custom or {}).items():
                args += ["--custom", f"{k}={v}"]
        args += ["--ros-args", *node.ros_args(values, params_file)]
        fh = open(logs / f"{key}.log", "wb")
        procs[key] = subprocess.Popen(
            args,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            preexec_fn=pdeathsig_preexec(signal.SIGTERM, cpus=_cpus_of(key, pinning)),
            process_group=0,
        )
        fh.close()
    return procs


def _start_in_process(params, bag, a, ex, ns, trust, monitor) -> list:
    from rclpy.parameter import Parameter

    from biped_sim_node.node import BipedSimNode
    from switching_policy_node.node import SwitchingPolicyNode
    from terrain_node.node import TerrainNode

    from .recorder import make_recorder_node

    def kw(d):
        k = {"parameter_overrides": [Parameter(n, value=v) for n, v in d.items()]}
        if ns:  # the same namespace and remaps the separate processes get
            k["cli_args"] = ["--ros-args", *T.ros_remap_args(ns)]
        return k

    try:
        loop_nodes = [
            SwitchingPolicyNode(**kw(params["switching_policy_node"])),
            TerrainNode(**kw(params["terrain_node"])),
            BipedSimNode(**kw(params["biped_sim_node"])),
        ]
        # the run's own publishers, known before the recorder subscribes (what the nodes published
        # while starting -- /robot_description, the first slopes ahead -- reaches it later, as
        # transient-local history)
        for n in loop_nodes:
            trust.gids.update(provenance.node_publisher_gids(n))
        rec = make_recorder_node(
            bag, namespace=ns, trust=trust, custom_data=recording_custom_data(params)
        )
        trust.gids.update(provenance.node_publisher_gids(rec))
        nodes = [rec, *loop_nodes]
    except (ValueError, RuntimeError) as exc:
        raise RunError(f"could not start the nodes: {exc}") from None
    for n in nodes:
        ex.add_node(n)
    return nodes


def _supervise(a, ex, monitor, procs, stop, t_start) -> int:
    last = time.monotonic()
    t_first = None
    t_done = None
    while True:
        ex.spin_once(timeout_sec=SUPERVISE_PERIOD_S)
        monitor.poll()
        if stop["sig"] is not None:
            _say(a, f"signal {signal.Signals(stop['sig']).name}: stopping")
            return 0
        for name, p in procs.items():
            if p.poll() is not None:
                raise RunError(
                    f"{name} exited with code {p.returncode} before the walk ended", code=1
                )
        n_state = monitor.recorder_counts.get(monitor.state_topic, 0)
        if t_first is None and n_state > 0:
            t_first = time.monotonic()
            _say(a, f"discovery done, first step seen after {t_first - t_start:.2f} s")
        n_done = monitor.decisions_done()
        now = time.monotonic()
        if n_done is not None:
            if monitor.recorder_has(n_done):
                _say(
                    a,
                    f"walk finished: {monitor.done['total_steps']} steps, "
                    f"{monitor.done['total_falls']} falls",
                )
                return 0
            t_done = t_done or now
            if now - t_done > RECORDER_GRACE_S:
                raise RunError(
                    f"the walk finished ({n_done} decisions) but the recorder holds only "
                    f"{monitor.recorder_counts.get(monitor.state_topic, 0)} states after "
                    f"{RECORDER_GRACE_S:g} s",
                    code=1,
                )
        if a.timeout and now - t_start > a.timeout:
            _say(a, f"timeout after {a.timeout:g} s: stopping")
            return 1
        if t_first is None and now - t_start > a.discovery_timeout + 30:
            raise RunError(
                "the walk did not start (discovery or startup failed); see the logs", code=1
            )
        if not a.quiet and now - last > 2.0:
            last = now
            _say(a, f"{n_state} decisions recorded")


def _settle(
    ex, monitor, quiet_s: float = 0.3, max_s: float = 3.0, catch_up_s: float = 15.0
) -> None:
    """
    Spin until the recorder's counts have not changed for ``quiet_s`` (at most ``max_s``).

    While the recorder lacks the terrain's or the policy's messages for the states it holds
    (``Monitor.recorder_lags``: discovery between the recorder and that node is still under way,
    0.3-2.5 s and more under load; a walk stopped early by a signal can end before it), it waits
    up to ``catch_up_s``: once matched, the node's transient-local history arrives, but only while
    the node still runs, and the terrain and the policy are stopped after this.
    """
    start = time.monotonic()
    last, since = dict(monitor.recorder_counts), start
    while True:
        now = time.monotonic()
        lagging = monitor.recorder_lags()
        if now - start >= (catch_up_s if lagging else max_s):
            return
        ex.spin_once(timeout_sec=0.05)
        monitor.poll()
        if monitor.recorder_counts != last:
            last, since = dict(monitor.recorder_counts), time.monotonic()
        elif time.monotonic() - since >= quiet_s and not lagging:
            return


def stop_verdicts(codes: dict, logs: Path) -> list:
    """
    Judge the exit codes of the run's processes once they were stopped: [(failed, line)].

    0 (and None, an in-process node) is a clean stop. :data:`runtime.TEARDOWN_TIMEOUT_EXIT_CODE`
    is a warning: the process had done its work and stopped, only releasing its ROS entities
    hung, and it ended itself. Any other code failed the run.
    """
    out = []
    for name, code in codes.items():
        log = logs / (name + ".log")
        if code == runtime.TEARDOWN_TIMEOUT_EXIT_CODE:
            out.append((False, f"metastable-walk: warning: {name} had stopped, but releasing its "
                        f"ROS entities hung; it ended itself after {runtime.TEARDOWN_TIMEOUT_S:g}"
                        f" s (stacks in {log})"))
        elif code not in (0, None):
            out.append((True, f"metastable-walk: {name} exited with code {code} (log: {log})"))
    return out


def _stop_all(procs: dict, inproc: list, settle=None, executor=None) -> dict:
    """
    Stop the run's processes in dependency order; return their exit codes.

    Stop in dependency order: the simulator (no new step starts), then -- once the step in
    flight has been answered and recorded (``settle``) -- terrain and policy, the recorder last.
    In-process nodes are taken out of ``executor`` before they are destroyed.
    """
    codes = {}
    if "biped_sim_node" in procs:
        codes["biped_sim_node"] = stop_process(
            procs["biped_sim_node"], signal.SIGINT, timeout=10.0
        )
        if settle is not None:
            settle()
    rest = [n for n in ("terrain_node", "switching_policy_node") if n in procs]
    for n in rest:
        if procs[n].poll() is None:
            procs[n].send_signal(signal.SIGINT)
    for n in rest:
        codes[n] = stop_process(procs[n], None, timeout=10.0)
    if "recorder" in procs:
        codes["recorder"] = stop_process(procs["recorder"], signal.SIGINT, timeout=20.0)
    for node in inproc:
        if hasattr(node, "close"):
            try:
                node.close()
            except Exception as exc:  # noqa: BLE001
                print(f"metastable-walk: closing the recording failed: {exc}", file=sys.stderr)
        if executor is not None:  # never destroy a node an executor still holds
            executor.remove_node(node)
        node.destroy_node()
    return codes


def _pin(a):
    """
    Pin this runner for ``--pin-cpus``; return {"biped_sim_node": CPUs, "others": CPUs}.

    None (and a note) with fewer than two CPUs: the walk runs unpinned.
    """
    plan = cpu_plan()
    if plan is None:
        _say(a, "--pin-cpus: fewer than two CPUs to run on; not pinned")
        return None
    pin_this_process(plan[1])
    return {"biped_sim_node": sorted(plan[0]), "others": sorted(plan[1])}


def _report(
    a, out, bag, rc, stop, wall, exit_codes, foreign_status: int = 0, pinning=None
) -> int:
    from metastable.io import recording
    from metastable.io.safeio import atomic_write_text, os_error_line

    if not bag.exists():
        return rc or 1
    try:
        tab = recording.load_step_table(bag)
    except recording.RecordingError as exc:
        print(f"metastable-walk: the recording could not be read: {exc}", file=sys.stderr)
        return rc or 1
    except OSError as exc:
        print(
            f"metastable-walk: the recording could not be read: {os_error_line(exc)}",
            file=sys.stderr,
        )
        return rc or 1
    s = recording.summary(tab)
    try:  # the recorder's receive time of the first state (wall clock, custom data)
        first = (int(tab.custom_data["wall_first_state_ns"]) - STARTED_NS) * 1e-9
    except (KeyError, TypeError, ValueError):
        first = None
    s.update(
        {
            "first_state_after_s": first,
            "recording": str(bag),
            "exit_code": rc,
            "run_wall_time_s": wall,
            "node_exit_codes": exit_codes,
            "stopped_by_signal": signal.Signals(stop["sig"]).name if stop["sig"] else None,
            "foreign_status_messages": int(foreign_status),
            "cpu_pinning": pinning,
        }
    )
    # atomically: a full disk leaves no empty or half summary.json, the bag stays as recorded
    try:
        atomic_write_text(out / "summary.json", json.dumps(s, indent=2) + "\n")
    except OSError as exc:
        print(
            "metastable-walk: error: cannot write the summary: "
            f"{os_error_line(exc, out / 'summary.json')}; "
            f"the recording {bag} is kept",
            file=sys.stderr,
        )
        return 2
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        lat = s["decision_latency_mean_ms"]
        print(
            f"steps {s['steps']}  falls {s['falls']}  walks {s['walks']}  "
            f"decisions {s['decisions']}\n"
            f"steps/s {s['steps_per_s']:.1f} (wall {s['wall_time_s']:.2f} s, "
            f"sim {s['sim_time_s']:.1f} s)\n"
            f"controller usage  1: {s['controller_usage']['1']}  2: {s['controller_usage']['2']}\n"
            f"decision latency  mean {lat:.3f} ms  p50 {s['decision_latency_p50_ms']:.3f} ms  "
            f"p99 {s['decision_latency_p99_ms']:.3f} ms\n"
            f"far from mesh {s['far_from_mesh']}  fall reasons {s['fall_reasons'] or '-'}\n"
            + (
                f"first state {first:.2f} s after the runner started (recorded)\n"
                if first is not None
                else ""
            )
            + (
                f"foreign messages (not the run's publishers; recorded apart, not counted above) "
                f"{s['foreign_messages']}\n"
                if s.get("foreign_messages")
                else ""
            )
            + f"recording {bag}"
            + ("" if s["complete_recording"] else " (incomplete)")
        )
    if rc == 0 and stop["sig"] is None and not s["complete_recording"]:
        return 1
    return rc


def main(argv=None) -> int:
    """Entry point of ``metastable-walk``; returns the exit code of :func:`run`."""
    a = build_parser().parse_args(argv)
    return run(a)


if __name__ == "__main__":
    sys.exit(main())
