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
metastable replay: publish a walk recording back onto live ROS topics, paced by its sim time.

Every recorded message is published with its recorded bytes (rclpy publishes serialized CDR
directly), in log-time order, under its recorded (stable) name -- or inside ``--namespace`` --
so RViz/Foxglove/ros2 tools on the same domain see /robot_description, /tf_static, /tf,
/joint_states, /terrain/markers and the step-loop topics as if the walk ran now. ``--rate R``
plays R seconds of sim time per wall second (0 = as fast as possible). Besides the recorded
/clock (one per step), a /clock tick is published whenever sim time has advanced by
``1/--clock-hz`` since the last one, so nodes with use_sim_time follow the motion smoothly.

QoS: /robot_description and /tf_static reliable + transient local (depth 1), everything else
reliable, volatile, keep all; ``--wait-subscribers N`` holds the start until every topic has N
subscribers, and at the end the replay waits (up to ACK_TIMEOUT_S) until its subscribers have
acknowledged every message, so that one that fell behind still gets the rest by retransmission.
DDS stays on this host (metastable_launch.dds), domain from $ROS_DOMAIN_ID.

Messages of foreign publishers (``/_foreign/...``, recorded apart by metastable-walk) are evidence,
not part of the walk: they are never replayed.

Exit codes (README "Exit codes"): 0 done or stopped by SIGINT/SIGTERM, 1 subscribers not matched
within --wait-timeout, 2 bad arguments or unreadable recording (one line on stderr).
"""

from __future__ import annotations


import math
import os
import signal
import sys
import time

from metastable.online import names

from . import dds, topics as T

#: How long the replay waits at its end for its subscribers to acknowledge every message [s].
ACK_TIMEOUT_S = 10.0

LATCHED = tuple(
    t.recorded for t in (*names.LOOP_TOPICS, *names.VIEWER_TOPICS) if t.qos == "latched"
)


def read_raw(path):
    """
    Read a recording for replay: its connections and its messages in log-time order.

    (connections {topic: msgtype}, [(log_time_ns, topic, bytes)] sorted by log time), without
    the messages of foreign publishers (/_foreign/...).
    """
    from rosbags.highlevel import AnyReader

    from metastable.io.recording import FOREIGN_PREFIX, resolve_recording

    p = resolve_recording(path)
    with AnyReader([p]) as reader:
        conns = [c for c in reader.connections if not c.topic.startswith(FOREIGN_PREFIX)]
        types = {c.topic: c.msgtype for c in conns}
        msgs = [(t, c.topic, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]
    msgs.sort(key=lambda m: m[0])
    return types, msgs


def build_parser():
    """Return the argument parser of ``metastable replay`` (one-line errors, exit status 2)."""
    from metastable.cli import OneLineParser  # a bad argument is one line and exit status 2

    ap = OneLineParser(prog="metastable replay", description=__doc__.strip().splitlines()[0])
    ap.add_argument("recording", help="bag directory, .mcap file or metastable-walk run folder")
    ap.add_argument(
        "--rate", type=float, default=1.0, help="sim seconds per wall second (0 = no pacing)"
    )
    ap.add_argument(
        "--namespace",
        default="",
        help="publish inside this namespace (default: the recorded names)",
    )
    ap.add_argument(
        "--clock-hz",
        type=float,
        default=100.0,
        help="extra /clock ticks per sim second (0 = only the recorded ones)",
    )
    ap.add_argument(
        "--wait-subscribers",
        type=int,
        default=0,
        help="wait until every topic has this many subscribers",
    )
    ap.add_argument("--wait-timeout", type=float, default=30.0, help="[s]")
    ap.add_argument("--topics", nargs="*", default=None, help="replay only these (recorded names)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    """
    Entry point of ``metastable replay``: republish a recording live; returns the exit code.

    Returns
    -------
    int
        0 done or stopped by SIGINT/SIGTERM; 1 ``--wait-subscribers`` not matched within
        ``--wait-timeout``; 2 bad arguments or an unreadable recording.

    """
    a = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if not (
        math.isfinite(a.rate)
        and a.rate >= 0
        and math.isfinite(a.clock_hz)
        and a.clock_hz >= 0
        and math.isfinite(a.wait_timeout)
        and a.wait_timeout >= 0
        and a.wait_subscribers >= 0
    ):
        print(
            "metastable replay: error: --rate, --clock-hz, --wait-timeout and --wait-subscribers "
            "must be "
            "finite and >= 0",
            file=sys.stderr,
        )
        return 2
    try:
        ns = T.validate_namespace(a.namespace)
    except ValueError as exc:
        print(f"metastable replay: error: {exc}", file=sys.stderr)
        return 2
    from metastable.io.recording import RecordingError

    try:
        types, msgs = read_raw(a.recording)
    except (RecordingError, OSError, ValueError) as exc:
        print(f"metastable replay: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - e.g. a truncated bag (inspect --recover)
        print(
            f"metastable replay: error: {a.recording} is not a readable recording ({exc}); "
            "an incomplete one can be rewritten with metastable inspect RECORDING --recover",
            file=sys.stderr,
        )
        return 2
    if a.topics is not None:
        msgs = [m for m in msgs if m[1] in a.topics]
        types = {k: v for k, v in types.items() if k in a.topics}
    domain = os.environ.get("ROS_DOMAIN_ID", "").strip()
    dds.apply_dds_env(int(domain) if domain else None, os.environ.get("ROS_LOG_DIR") or None)

    import rclpy
    from rclpy.duration import Duration
    from rosgraph_msgs.msg import Clock

    stop = {"sig": None}

    def on_signal(signum, _frame):
        stop["sig"] = signum

    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = rclpy.create_node(f"metastable_replay_{os.getpid()}")
    rc = 0
    try:
        keep_all = T.qos_profile("replay")
        pubs = {}
        for topic, msgtype in types.items():
            qos = T.qos_profile("latched") if topic in LATCHED else keep_all
            pubs[topic] = node.create_publisher(T.message_class(msgtype), f"{ns}{topic}", qos)
        clock_pub = pubs.get(names.CLOCK) or node.create_publisher(
            Clock, f"{ns}{names.CLOCK}", keep_all
        )
        if a.wait_subscribers > 0:
            end = time.monotonic() + a.wait_timeout
            while any(p.get_subscription_count() < a.wait_subscribers for p in pubs.values()):
                if time.monotonic() > end or stop["sig"] is not None:
                    if stop["sig"] is None:
                        print(
                            f"metastable replay: subscribers not matched within "
                            f"{a.wait_timeout:g} s",
                            file=sys.stderr,
                        )
                        rc = 1
                    return rc
                rclpy.spin_once(node, timeout_sec=0.02)
        if not a.quiet:
            print(
                f"[metastable replay] {len(msgs)} messages on {len(pubs)} topics, "
                f"{(msgs[-1][0] - msgs[0][0]) * 1e-9 if msgs else 0:.1f} s of sim time "
                f"at rate {a.rate:g}",
                flush=True,
            )
        t_sim0 = msgs[0][0] if msgs else 0
        t_wall0 = time.monotonic()
        tick = int(1e9 / a.clock_hz) if a.clock_hz > 0 else 0
        last_clock = None
        from builtin_interfaces.msg import Time

        for t, topic, data in msgs:
            if stop["sig"] is not None:
                break
            if a.rate > 0:
                delay = t_wall0 + (t - t_sim0) * 1e-9 / a.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if tick and topic != names.CLOCK and (last_clock is None or t - last_clock >= tick):
                clock_pub.publish(
                    Clock(clock=Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000))
                )
                last_clock = t
            pubs[topic].publish(data)
            if topic == names.CLOCK:
                last_clock = t
        # let reliable samples reach their readers before the participant goes away: a reader
        # that fell behind gets the rest by retransmission, which needs this writer alive
        # (a fixed 1 s here lost 21 of 30 states to a busy reader once)
        end = time.monotonic() + ACK_TIMEOUT_S
        for pub in {id(p): p for p in (*pubs.values(), clock_pub)}.values():
            left = end - time.monotonic()
            if stop["sig"] is not None or left <= 0:
                break
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                print(f"metastable replay: warning: {pub.topic_name} not acknowledged by every "
                      f"subscriber within {ACK_TIMEOUT_S:g} s", file=sys.stderr)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    return rc


if __name__ == "__main__":
    sys.exit(main())
