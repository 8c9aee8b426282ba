"""Policy agent: the controller of each step from a policy table (the core of ``switching_policy_node``)."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

from metastable import terrain as _terrain
from metastable.online.common import validate_controller, validate_slope_rad, validate_state


@dataclasses.dataclass(frozen=True)
class Decision:
    """The policy's choice for one pre-impact state (:meth:`PolicyAgent.decide`).

    Attributes
    ----------
    controller : int
        Controller zeta to apply, 1 or 2.
    distance : float
        Squared weighted distance to the nearest mesh state (paper eq. 15; units of the table's
        d_max, dimensionless).
    mesh_index : int
        Index of the nearest mesh state of the table.
    far : bool
        ``distance`` above the agent's far threshold (outside the mesh's resolution).
    slope_index : int
        Index into the slope set S of the lookahead used for the lookup (Table II's columns).
    next_slope_index : int
        Index into S of the next step's lookahead used (a two-step table); -1 for a one-step
        table, which does not read it.

    """

    controller: int
    distance: float      # squared weighted distance to the nearest mesh state (eq. 15)
    mesh_index: int
    far: bool            # distance > far threshold (state outside the mesh's resolution)
    slope_index: int     # index into S of the lookahead used for the lookup
    next_slope_index: int = -1  # index into S of the next step's lookahead (two-step tables)


POLICY_ENV = "METASTABLE_POLICY"
"""Environment variable naming the default policy table (a path to a .npz)."""
CWD_POLICY = Path("policies") / "default.npz"
"""The default table relative to the working directory (the repository's committed table)."""


def default_policy_candidates() -> list[Path]:
    """Return where the default policy table is looked for, in order.

    ``$METASTABLE_POLICY`` when set, else ``./policies/default.npz`` of the working directory
    (the repository root for ``scripts/main.sh``, the tests and the benchmarks). Nothing is
    looked for relative to the installed package, which works for non-editable installs too.

    Returns
    -------
    list of pathlib.Path
    """
    env = os.environ.get(POLICY_ENV)
    return [Path(env)] if env else [Path.cwd() / CWD_POLICY]


def default_policy_path() -> Path:
    """Return the default policy table: ``$METASTABLE_POLICY``, else ./policies/default.npz.

    Raises
    ------
    FileNotFoundError
        Naming the place looked at and how to give a table, when there is none.
    """
    cands = default_policy_candidates()
    for c in cands:
        if c.is_file():
            return c
    where = (f"${POLICY_ENV} names {cands[0]}, which does not exist" if os.environ.get(POLICY_ENV)
             else f"${POLICY_ENV} is unset and {cands[0]} does not exist")
    raise FileNotFoundError(f"no default policy table: {where}; pass a table explicitly "
                            f"(metastable-walk --policy, the policy node's policy_path), set "
                            f"${POLICY_ENV}, or run from the repository root (build one with "
                            f"metastable policy ...)")


class PolicyAgent:
    """Wraps a policy table: validates inputs, chooses the controller, flags far-from-mesh states.

    Parameters
    ----------
    table : a ``metastable.policy_table.PolicyTable`` (anything with ``choose(state, slope_deg)
        -> (controller, distance, mesh_index)`` and a ``metadata`` dict; a two-step table, format
        version 2, also has ``lookahead_steps == 2`` and ``choose(state, slope_deg,
        next_slope_deg)``).
    far_factor : float
        A state is *far* from the mesh when its squared weighted distance exceeds
        ``far_factor * d_max`` (``d_max`` from the table's metadata: below it Algorithm 1 snaps a
        state to the mesh). ``far_distance`` overrides the threshold directly.
    """

    def __init__(self, table, *, far_factor: float = 1.0, far_distance: float | None = None):
        self.table = table
        meta = getattr(table, "metadata", None) or {}
        self.metadata = dict(meta) if isinstance(meta, dict) else {}
        if far_distance is None:
            ff = float(far_factor)
            if not math.isfinite(ff) or ff <= 0:
                raise ValueError(f"far_factor must be finite and > 0, got {far_factor!r}")
            d_max = self.metadata.get("d_max")
            try:
                d_max = float(d_max)
            except (TypeError, ValueError):
                d_max = None
            far_distance = ff * d_max if d_max is not None and math.isfinite(d_max) and d_max > 0 else math.inf
        self.far_distance = float(far_distance)
        steps = getattr(table, "lookahead_steps", 1)
        if steps not in (1, 2):
            raise ValueError(f"policy table with lookahead_steps {steps!r}: only 1 or 2 are known")
        self.lookahead_steps = int(steps)  # coming slopes the table needs per state (2: two-step)

    @classmethod
    def from_file(cls, path=None, *, build_index: bool = True, **kwargs) -> "PolicyAgent":
        """Load a policy table (``metastable.policy_table.load_policy_table``) into an agent.

        Parameters
        ----------
        path : path, optional
            The .npz table; None or '' = the default table (:func:`default_policy_path`).
        build_index : bool
            Build the nearest-state index now (default), else at the first decision (a caller
            that only checks the table: ~0.5 s less).
        **kwargs
            ``far_factor`` or ``far_distance`` (see the class).

        Raises
        ------
        ValueError
            A missing or unreadable table, with a clear message.
        FileNotFoundError
            No default table (``path`` None).

        """
        p = default_policy_path() if path in (None, "") else Path(path)
        if not p.is_file():
            raise ValueError(f"policy table {p} does not exist")
        from metastable.io.policy_table import load_policy_table
        try:
            table = load_policy_table(p, build_index=build_index)
        except Exception as exc:  # noqa: BLE001 - a corrupt file must become a clear error
            text = str(exc)
            if str(p) not in text:
                text = f"policy table {p} could not be loaded: {type(exc).__name__}: {text}"
            raise ValueError(text) from None
        agent = cls(table, **kwargs)
        agent.path = p
        return agent

    def decide(self, state, slope_rad, next_slope_rad=None) -> Decision:
        """Choose the controller for the step from ``state`` whose upcoming slope is ``slope_rad``.

        The paper's switching policy read from the table: the nearest mesh state under the weighted
        distance of eq. 15, then the table's controller for the lookahead's member of S (and, for a
        two-step table, the next step's lookahead's member of S: ``PolicyTable.choose(state,
        slope, next_slope)``).

        Parameters
        ----------
        state : array_like, shape (10,)
            Pre-impact state q1..q5 [rad], dq1..dq5 [rad/s].
        slope_rad : float
            The lookahead slope gamma[n] [rad].
        next_slope_rad : float, optional
            The lookahead of the step after it, gamma[n+1] [rad]: needed by a two-step table,
            ignored (not even validated) by a one-step table.

        Returns
        -------
        Decision

        Raises
        ------
        ValueError
            A state or slope out of their domain, or a two-step table without ``next_slope_rad``.

        """
        x = validate_state(state)
        s = validate_slope_rad(slope_rad, "lookahead slope")
        slope_deg = math.degrees(s)
        if self.lookahead_steps == 2:
            if next_slope_rad is None:
                raise ValueError("a two-step policy table (lookahead_steps 2) needs the next step's "
                                 "lookahead too; the terrain tells only one slope (terrain_node "
                                 "lookahead_steps:=2)")
            n = validate_slope_rad(next_slope_rad, "next lookahead slope")
            next_deg = math.degrees(n)
            controller, distance, mesh_index = self.table.choose(x, slope_deg, next_deg)
            k = int(_terrain.slope_index(next_deg))
        else:
            controller, distance, mesh_index = self.table.choose(x, slope_deg)
            k = -1
        c = validate_controller(controller)
        d = float(distance)
        return Decision(c, d, int(mesh_index), bool(d > self.far_distance),
                        int(_terrain.slope_index(slope_deg)), k)
