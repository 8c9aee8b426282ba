"""The closed loop in one process: terrain -> policy -> simulator (the reference for the ROS stack)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from metastable.online.agent import PolicyAgent
from metastable.online.names import STATE_DIM
from metastable.online.session import SimulatorSession
from metastable.online.terrain_stream import TerrainStream, check_lookahead_steps


@dataclasses.dataclass
class WalkLog:
    """Per-decision record of a closed-loop run (arrays, one row per decision)."""

    global_step: np.ndarray
    walk: np.ndarray
    walk_step: np.ndarray
    sim_time_ns: np.ndarray
    state: np.ndarray            # (K, 10)
    slope_rad: np.ndarray
    lookahead_rad: np.ndarray
    controller: np.ndarray
    distance: np.ndarray
    mesh_index: np.ndarray
    far: np.ndarray
    failed: np.ndarray
    reason: list
    walks: list                  # WalkStats of every walk
    wall_time_s: float
    decision_time_s: np.ndarray  # time spent in PolicyAgent.decide per decision
    next_lookahead_rad: np.ndarray | None = None  # lookahead of step g + 1 told at g (two slopes told)

    @property
    def steps(self) -> int:
        """Successful steps (decisions that did not fall)."""
        return int(np.count_nonzero(~self.failed))

    @property
    def falls(self) -> int:
        """Decisions whose step fell."""
        return int(np.count_nonzero(self.failed))

    def __len__(self) -> int:
        return int(self.global_step.size)


def closed_loop_walk(agent: PolicyAgent, terrain: TerrainStream, session: SimulatorSession,
                     *, max_decisions: int | None = None, lookahead_steps: int | None = None,
                     clock=time.perf_counter) -> WalkLog:
    """Run terrain -> policy -> simulator in one process until the session is finished.

    The same objects built with the same parameters as the nodes' give the same per-step states,
    slopes and choices as the three-process ROS loop (bit for bit: the integration test's reference).
    Per step: the terrain's slope and lookahead of the state's global index, the policy's choice
    from the state and the lookahead (paper eq. 37's policy, read from the table), the step map
    ``h(x, gamma, zeta)`` (paper eq. 5) on the true slope. With two slopes told
    (``lookahead_steps`` 2, as ``terrain_node``'s parameter) the policy also gets the lookahead of
    step ``g + 1`` (:meth:`TerrainStream.lookaheads_rad`); a two-step table uses it.

    Parameters
    ----------
    agent : PolicyAgent
        The policy.
    terrain : TerrainStream
        Slopes by global step index.
    session : SimulatorSession
        The simulator, not finished; its limits (``max_steps``, ``max_falls``, ``reset_on_fall``)
        end the run.
    max_decisions : int, optional
        Safety cap for sessions without limits.
    lookahead_steps : int, optional
        Slopes the terrain tells per state, 1 or 2 (default: the table's, ``agent.lookahead_steps``).
    clock : callable
        Wall clock [s] for the timings.

    Returns
    -------
    WalkLog
        One row per decision, the walks' statistics and the wall times [s].

    Raises
    ------
    ValueError
        The session is finished already, or has no limit and no ``max_decisions`` is given, or
        ``lookahead_steps`` is not 1 or 2, or a two-step table is told one slope only.

    """
    told = agent.lookahead_steps if lookahead_steps is None else check_lookahead_steps(lookahead_steps)
    if told < agent.lookahead_steps:
        raise ValueError("a two-step policy table needs the terrain to tell two slopes (lookahead_steps 2)")
    if session.finished:
        raise ValueError("the session is already finished")
    if max_decisions is None and not (session.max_steps or session.max_falls
                                      or not session.reset_on_fall):
        raise ValueError("the session has no limit (max_steps, max_falls or reset_on_fall=False); "
                         "pass max_decisions")
    rows = {k: [] for k in ("global_step", "walk", "walk_step", "sim_time_ns", "state", "slope_rad",
                            "lookahead_rad", "controller", "distance", "mesh_index", "far", "failed",
                            "reason", "decision_time_s", "next_lookahead_rad")}
    t0 = clock()
    n = 0
    while not session.finished and (max_decisions is None or n < max_decisions):
        cur = session.current
        smp = terrain.sample(cur.global_step)
        nxt = terrain.lookaheads_rad(cur.global_step, 2)[1] if told == 2 else None
        td = clock()
        dec = agent.decide(cur.state, smp.lookahead_rad, nxt)
        rows["decision_time_s"].append(clock() - td)
        out = session.apply(dec.controller, smp.slope_rad)
        rows["global_step"].append(cur.global_step)
        rows["walk"].append(cur.walk)
        rows["walk_step"].append(cur.walk_step)
        rows["sim_time_ns"].append(cur.sim_time_ns)
        rows["state"].append(cur.state)
        rows["slope_rad"].append(smp.slope_rad)
        rows["lookahead_rad"].append(smp.lookahead_rad)
        rows["next_lookahead_rad"].append(np.nan if nxt is None else nxt)
        rows["controller"].append(dec.controller)
        rows["distance"].append(dec.distance)
        rows["mesh_index"].append(dec.mesh_index)
        rows["far"].append(dec.far)
        rows["failed"].append(out.failed)
        rows["reason"].append(out.reason)
        n += 1
    wall = clock() - t0
    if not session.finished:
        session.finish()
    st = np.array(rows["state"], dtype=float).reshape(-1, STATE_DIM)
    return WalkLog(
        global_step=np.array(rows["global_step"], dtype=np.int64),
        walk=np.array(rows["walk"], dtype=np.int64),
        walk_step=np.array(rows["walk_step"], dtype=np.int64),
        sim_time_ns=np.array(rows["sim_time_ns"], dtype=np.int64),
        state=st,
        slope_rad=np.array(rows["slope_rad"], dtype=float),
        lookahead_rad=np.array(rows["lookahead_rad"], dtype=float),
        controller=np.array(rows["controller"], dtype=np.int8),
        distance=np.array(rows["distance"], dtype=float),
        mesh_index=np.array(rows["mesh_index"], dtype=np.int64),
        far=np.array(rows["far"], dtype=bool),
        failed=np.array(rows["failed"], dtype=bool),
        reason=rows["reason"],
        walks=list(session.walks),
        wall_time_s=wall,
        decision_time_s=np.array(rows["decision_time_s"], dtype=float),
        next_lookahead_rad=np.array(rows["next_lookahead_rad"], dtype=float) if told == 2 else None,
    )
