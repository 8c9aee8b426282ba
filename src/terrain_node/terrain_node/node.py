"""terrain_node: the slope of every step, for the simulator (true) and the policy (lookahead).

A thin adapter over :class:`metastable.online.TerrainStream`. For every pre-impact state on
``biped/pre_impact_state`` it publishes, with the state's header (stamp = sim time of that state,
frame_id = its step id), the lookahead on ``terrain/lookahead`` and the true slope on
``terrain/slope`` (geometry_msgs/Vector3Stamped, ``vector.x`` = slope [rad], positive uphill).
The slope depends only on the seed and the global step index in the frame_id.
"""

from __future__ import annotations

import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from metastable_node_common.loop import (
    STATE_TOPIC, SLOPE_TOPIC, LOOKAHEAD_TOPIC, DIAGNOSTICS_TOPIC, step_qos)
from metastable_node_common.runtime import run_node
from sensor_msgs.msg import JointState

from metastable import online, terrain

PROG = "terrain_node"


class TerrainNode(Node):
    def __init__(self, **kwargs):
        super().__init__("terrain_node", **kwargs)
        self._declare()
        p = {n: self.get_parameter(n).value for n in
             ("mean_deg", "sigma_deg", "seed", "discretisation", "slope_file", "replay_loop",
              "lookahead_noise_deg", "qos_depth", "max_jump")}
        if p["slope_file"]:
            self.stream = online.TerrainStream.from_file(
                p["slope_file"], seed=p["seed"], lookahead_noise_deg=p["lookahead_noise_deg"],
                replay_loop=p["replay_loop"])
            src = f"replaying {p['slope_file']}"
        else:
            self.stream = online.TerrainStream(
                p["mean_deg"], p["sigma_deg"], p["seed"], lookahead_noise_deg=p["lookahead_noise_deg"],
                discretisation=p["discretisation"])
            src = f"N({p['mean_deg']:g}, {p['sigma_deg']:g}^2) deg on S ({p['discretisation']}), seed {p['seed']}"
        qos = step_qos(p["qos_depth"])
        self.pub_lookahead = self.create_publisher(Vector3Stamped, LOOKAHEAD_TOPIC, qos)
        self.pub_slope = self.create_publisher(Vector3Stamped, SLOPE_TOPIC, qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 100)
        self.sub_state = self.create_subscription(JointState, STATE_TOPIC, self.on_state, qos)
        self.published = 0
        self.errors = 0
        self.max_jump = int(p["max_jump"])
        self.guard = online.StepIndexGuard(self.max_jump)
        self.get_logger().info(f"terrain: {src}; lookahead noise {p['lookahead_noise_deg']:g} deg")

    def _declare(self):
        def d(name, default, desc, *, fr=None, ir=None):
            kw = dict(description=desc, read_only=True)
            if fr is not None:
                kw["floating_point_range"] = [FloatingPointRange(from_value=fr[0], to_value=fr[1], step=0.0)]
            if ir is not None:
                kw["integer_range"] = [IntegerRange(from_value=ir[0], to_value=ir[1], step=1)]
            self.declare_parameter(name, default, ParameterDescriptor(**kw))

        d("mean_deg", 0.0, "Mean of the slope distribution N(mean, sigma^2) [deg], positive uphill.",
          fr=(-10.0, 10.0))
        d("sigma_deg", 1.0, "Standard deviation of the slope distribution [deg]; 0 = constant slope.",
          fr=(0.0, 10.0))
        d("seed", 0, "Seed of the slope stream (child 0 of SeedSequence(seed); noise uses child 1).",
          ir=(0, 2**31 - 1))
        d("discretisation", "pdf", "How N(mean, sigma^2) is put on S: 'pdf' (the chain's law) or 'cdf' "
          "(= a continuous draw snapped to the nearest slope of S).")
        d("slope_file", "", "Replay slopes [deg] from this file (text or .npy, members of S) instead of "
          "drawing them; empty = draw.")
        d("replay_loop", True, "Start the replayed sequence again when it is exhausted (else no slope is "
          "published for later steps and the walk stalls with a logged error).")
        d("lookahead_noise_deg", 0.0, "Standard deviation of Gaussian noise added to the lookahead only [deg].",
          fr=(0.0, 10.0))
        d("max_jump", 100000, "Budget of step indices that may be skipped over in the whole run: a state "
          "whose step index jumps beyond the largest one served counts its gap against it, and is "
          "rejected once the total would exceed this (corrupt or forged step ids must not make the node "
          "draw millions of slopes; metastable.online.StepIndexGuard).", ir=(1, 10**8))
        d("qos_depth", 5000, "History depth of the step-loop topics (reliable, transient local, keep last).",
          ir=(10, 1_000_000))

    def _error(self, text: str, header=None):
        self.errors += 1
        self.get_logger().error(text)
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        st = DiagnosticStatus(level=DiagnosticStatus.ERROR, name="terrain_node: input", message=text,
                              hardware_id="terrain_node")
        if header is not None:
            st.values = [KeyValue(key="frame_id", value=str(header.frame_id)),
                         KeyValue(key="stamp_ns", value=str(online.join_ns(header.stamp.sec, header.stamp.nanosec)))]
        arr.status = [st]
        self.pub_diag.publish(arr)

    def on_state(self, msg: JointState) -> None:
        try:
            g, _, _ = online.parse_step_id(msg.header.frame_id)
            self.guard.check(g)
            smp = self.stream.sample(g)
        except (ValueError, online.TerrainExhausted) as exc:
            self._error(f"no slope for pre-impact state (frame_id {msg.header.frame_id!r}): {exc}", msg.header)
            return
        sl = Vector3Stamped()
        sl.header = msg.header
        sl.vector.x = smp.slope_rad
        self.pub_slope.publish(sl)  # first: the simulator starts computing the step with it
        la = Vector3Stamped()
        la.header = msg.header
        la.vector.x = smp.lookahead_rad
        self.pub_lookahead.publish(la)
        self.published += 1
        self.guard.served(g)


def main(args=None) -> int:
    return run_node(PROG, __doc__.splitlines()[0], TerrainNode, args, config_errors=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
