"""Period-one gaits: fixed points x* = h(x*, gamma, zeta) of the step map on a constant slope.

The fixed point is found by walking (iterating the map, which converges for stable gaits) and
then Newton's method on F(x) = h(x) - x with a forward-difference Jacobian evaluated in parallel.
Gait *search* runs with the stance-foot friction check off (SPEC.md section 7: friction is logged,
not enforced, during the search); :attr:`Gait.valid` then says whether the configured model
(friction enforced) accepts the gait, and :attr:`Gait.max_friction_ratio` reports |F_t|/F_n.

Stability. The step map is only piecewise smooth (saturation, |sigma|^0.4, sampled control), so
finite-difference eigenvalues are reported but stability is judged, as SPEC.md advises, by the
decay of small perturbations over many steps under the configured model
(:attr:`Gait.stable`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.control import validate_controller
from metastable.dynamics.model import points
from metastable.dynamics.step import FAILURE_REASONS, step, step_batch, validate_slope_rad


class GaitNotFound(RuntimeError):
    """No period-one gait was found for this controller and slope."""


@dataclasses.dataclass
class Gait:
    """A period-one gait: the fixed point x* = h(x*, gamma, zeta) of the step map and its stability.

    Angles in radians, the state a pre-impact state [rad, rad/s]; lengths [m], times [s].
    """
    controller: int
    slope_rad: float
    state: np.ndarray
    step_length_m: float
    step_time_s: float
    speed_mps: float
    eigenvalues: np.ndarray     # moduli of the FD Jacobian's eigenvalues, descending
    spectral_radius: float
    residual: float             # max |h(x*) - x*|
    valid: bool                 # the configured model (friction enforced) accepts the step
    failure_reason: str | None  # why not valid
    max_friction_ratio: float   # max |F_t| / F_n over the swing phase
    perturbation_decay: float   # max over trials of |x_100 - x*| / |x_0 - x*|
    stable: bool

    @property
    def slope_deg(self) -> float:
        """The gait's slope gamma [deg]."""
        return math.degrees(self.slope_rad)

    def to_dict(self) -> dict:
        """The gait as plain JSON types (slope in degrees, as the command line prints it)."""
        return {
            "controller": self.controller,
            "slope_deg": self.slope_deg,
            "state": [float(v) for v in self.state],
            "step_length_m": self.step_length_m,
            "step_time_s": self.step_time_s,
            "speed_mps": self.speed_mps,
            "eigenvalues": [float(v) for v in self.eigenvalues],
            "spectral_radius": self.spectral_radius,
            "residual": self.residual,
            "valid": self.valid,
            "failure_reason": self.failure_reason,
            "max_friction_ratio": self.max_friction_ratio,
            "perturbation_decay": self.perturbation_decay,
            "stable": self.stable,
        }


def seed_state(controller: int) -> np.ndarray:
    """A rough pre-impact state to start gait searches from: the landing posture of the controller's
    second reference set with both feet on flat ground, moving forward."""
    from scipy.optimize import brentq

    from metastable.dynamics.control import REFERENCES_RAD

    ref = REFERENCES_RAD[controller - 1]
    th2, q4, q5 = ref[1], ref[4], ref[5]

    def foot_height(th1):
        return points(np.array([th1 - q5, th2 - q5, 0.0, q4, q5]))["foot2"][1]

    th1 = brentq(foot_height, math.radians(140), math.radians(180))
    q = np.array([th1 - q5, th2 - q5, 0.0, q4, q5])
    return np.concatenate([q, [-1.2, 0.0, 0.0, 0.0, 0.0]])


def _search_config(config: ModelConfig) -> ModelConfig:
    return config.replace(friction_check="off")


def _jacobian(x, slope, controller, config, eps, central):
    """Finite-difference Jacobian of h at x (columns = d h / d x_j), evaluated as one batch."""
    n = 10
    E = np.eye(n) * eps
    if central:
        X = np.vstack([x + E, x - E])
    else:
        X = np.vstack([x[None, :], x + E])
    nxt, codes, _, _ = step_batch(X, np.full(len(X), slope), np.full(len(X), controller), config)
    if np.any(codes != 0):
        bad = FAILURE_REASONS[int(codes[codes != 0][0])]
        raise GaitNotFound(f"step map fails near the candidate fixed point ({bad})")
    if central:
        return (nxt[:n] - nxt[n:]).T / (2 * eps), None
    return (nxt[1:] - nxt[0]).T / eps, nxt[0]


def find_gait(controller, slope_rad, config: ModelConfig = DEFAULT_CONFIG, initial_state=None,
              max_walk: int = 80, tol: float = 1e-10, perturbation_trials: int = 6,
              perturbation_steps: int = 100, seed: int = 0) -> Gait:
    """Period-one gait of ``controller`` (1 or 2) on a constant slope [rad].

    Raises GaitNotFound if neither walking nor Newton's method reaches a fixed point.
    """
    c = validate_controller(controller)
    s = validate_slope_rad(slope_rad)
    search = _search_config(config)
    x = seed_state(c) if initial_state is None else np.asarray(initial_state, dtype=float).copy()

    # 1. walk: the map itself converges onto a stable gait
    for _ in range(max_walk):
        r = step(x, s, c, search)
        if r.failed:
            break
        dx = np.max(np.abs(r.next_state - x))
        x = r.next_state
        if dx < 1e-9:
            break
    # 2. Newton polish (also finds unstable gaits near the walked state)
    residual = np.inf
    for _ in range(30):
        try:
            J, hx = _jacobian(x, s, c, search, 1e-7, central=False)
        except GaitNotFound:
            break
        F = hx - x
        residual = float(np.max(np.abs(F)))
        if residual < tol:
            break
        try:
            dx = np.linalg.solve(J - np.eye(10), -F)
        except np.linalg.LinAlgError:
            break
        lam = 1.0
        for _ls in range(12):
            r = step(x + lam * dx, s, c, search)
            if not r.failed and np.max(np.abs(r.next_state - (x + lam * dx))) < residual:
                break
            lam *= 0.5
        x = x + lam * dx
    r = step(x, s, c, search, trajectory=True)
    if r.failed:
        raise GaitNotFound(f"no period-one gait for controller {c} on {math.degrees(s):g} deg "
                           f"(the step map fails: {r.reason})")
    residual = float(np.max(np.abs(r.next_state - x)))
    if residual > 1e-7:
        raise GaitNotFound(f"no period-one gait for controller {c} on {math.degrees(s):g} deg "
                           f"(Newton stalled at residual {residual:.2e})")
    x = r.next_state
    # friction ratio over the swing phase on the gait
    g = r.trajectory["grf"]
    fn = -math.sin(s) * g[:, 0] + math.cos(s) * g[:, 1]
    ft = math.cos(s) * g[:, 0] + math.sin(s) * g[:, 1]
    max_ratio = float(np.max(np.abs(ft) / np.where(fn > 0, fn, np.nan))) if np.all(fn > 0) else math.inf
    checked = step(x, s, c, config)
    valid = not checked.failed
    # eigenvalues of the FD Jacobian (central differences)
    try:
        J, _ = _jacobian(x, s, c, search, 1e-6, central=True)
        eig = np.sort(np.abs(np.linalg.eigvals(J)))[::-1]
    except GaitNotFound:
        eig = np.full(10, np.nan)
    # perturbation decay under the configured model
    decay = math.inf
    if valid and perturbation_trials == 0:
        decay = math.nan
    elif valid:
        rng = np.random.default_rng(seed)
        d0 = 1e-5
        P = x + d0 * rng.standard_normal((perturbation_trials, 10))
        alive = np.ones(perturbation_trials, dtype=bool)
        for _ in range(perturbation_steps):
            nxt, codes, _, _ = step_batch(P, np.full(len(P), s), np.full(len(P), c), config)
            alive &= codes == 0
            if not alive.all():
                break
            P = nxt
        if alive.all():
            decay = float(np.max(np.max(np.abs(P - x), axis=1)) / d0)
    if math.isnan(decay):  # no perturbation trials requested: fall back on the FD spectrum
        stable = bool(valid and eig[0] < 1.0)
    else:
        stable = bool(valid and decay < 0.5)
    return Gait(controller=c, slope_rad=s, state=x, step_length_m=float(r.step_length_m),
                step_time_s=float(r.duration_s), speed_mps=float(r.step_length_m / r.duration_s),
                eigenvalues=eig, spectral_radius=float(eig[0]), residual=residual, valid=valid,
                failure_reason=None if valid else checked.reason, max_friction_ratio=max_ratio,
                perturbation_decay=decay, stable=stable)


def find_gait_continued(controller, slope_rad, config: ModelConfig = DEFAULT_CONFIG, **kwargs) -> Gait:
    """:func:`find_gait` from the seed state, falling back to continuation in 0.5 deg steps from the
    controller's home slope when the direct search fails."""
    c = validate_controller(controller)
    s = validate_slope_rad(slope_rad)
    try:
        return find_gait(c, s, config, **kwargs)
    except GaitNotFound as exc:
        first_error = exc
    home = math.radians(HOME_SLOPE_DEG[c])
    n = max(2, int(math.ceil(abs(s - home) / math.radians(0.5))) + 1)
    x = None
    g = None
    for v in np.linspace(home, s, n):
        try:
            g = find_gait(c, float(v), config, initial_state=x, perturbation_trials=0)
        except GaitNotFound:
            raise first_error from None
        x = g.state
    return find_gait(c, s, config, initial_state=x, **kwargs)


@functools.lru_cache(maxsize=64)
def _cached_start(controller: int, slope_deg: float, config: ModelConfig) -> np.ndarray:
    home = HOME_SLOPE_DEG[controller]
    n = int(round(abs(home - slope_deg) / 0.5))
    candidates = [slope_deg + k * 0.5 * math.copysign(1.0, home - slope_deg) for k in range(n + 1)] + [home]
    for s in candidates:
        try:
            g = find_gait_continued(controller, math.radians(s), config, perturbation_trials=0)
        except GaitNotFound:
            continue
        if g.valid:
            return g.state
    raise GaitNotFound(f"controller {controller} has no valid gait between {slope_deg:g} and {home:g} deg")


def default_start_state(controller: int = 1, config: ModelConfig = DEFAULT_CONFIG, slope_deg: float = 0.0) -> np.ndarray:
    """Pre-impact state at which walks and meshing start: the controller's period-one gait on
    ``slope_deg``, or, if that gait does not exist or violates a validity condition (e.g. friction),
    the gait on the nearest slope towards the controller's home slope (0.5 deg steps) that is valid."""
    return _cached_start(validate_controller(controller), float(slope_deg), config).copy()


HOME_SLOPE_DEG = {1: -3.0, 2: 3.0}
"""Slope on which each controller's gait search starts (well inside its walking range)."""


def slope_scan(controller, slopes_rad, config: ModelConfig = DEFAULT_CONFIG, **kwargs) -> list:
    """Gaits along a sequence of slopes by continuation: slopes are visited outwards from the
    controller's home slope (:data:`HOME_SLOPE_DEG`) and each search starts from the fixed point
    of the nearest slope already solved (falling back to :func:`seed_state`). Missing gaits are
    ``None``."""
    c = validate_controller(controller)
    slopes = [float(v) for v in slopes_rad]
    home = math.radians(HOME_SLOPE_DEG[c])
    order = np.argsort([abs(v - home) for v in slopes], kind="stable")
    results: list = [None] * len(slopes)
    for idx in order:
        solved = [j for j in range(len(slopes)) if results[j] is not None]
        inits = []
        if solved:
            j = min(solved, key=lambda j: abs(slopes[j] - slopes[idx]))
            inits.append(results[j].state)
        inits.append(None)
        for init in inits:
            try:
                results[idx] = find_gait(c, slopes[idx], config, initial_state=init, **kwargs)
                break
            except GaitNotFound:
                continue
    return results


def constant_slope_walks(start_states, slopes_rad, controllers, steps: int, config: ModelConfig = DEFAULT_CONFIG):
    """Walk each (start state, slope, controller) for ``steps`` steps on its constant slope, all in
    parallel. Returns (final_states (K, 10), survived (K,) bool, fail_codes (K,) int8)."""
    X = np.array(start_states, dtype=float, copy=True)
    S = np.asarray(slopes_rad, dtype=float)
    C = np.asarray(controllers)
    alive = np.ones(len(X), dtype=bool)
    codes_out = np.zeros(len(X), dtype=np.int8)
    for _ in range(steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        nxt, codes, _, _ = step_batch(X[idx], S[idx], C[idx], config)
        ok = codes == 0
        X[idx[ok]] = nxt[ok]
        codes_out[idx[~ok]] = codes[~ok]
        alive[idx[~ok]] = False
    return X, alive, codes_out


def initial_mesh_states(config: ModelConfig = DEFAULT_CONFIG, steps: int = 100, slopes_deg=None):
    """The paper's initial set P_i (Section IV): for each controller and each slope of S, walk
    ``steps`` steps on that constant slope from the controller's gait on its home slope; the final
    states of the walks that did not fall form P_i.

    Returns (states (M, 10), meta) with meta listing (controller, slope_deg) of each kept walk.
    """
    from metastable.terrain import SLOPES_DEG

    slopes = np.asarray(SLOPES_DEG if slopes_deg is None else slopes_deg, dtype=float)
    starts = {c: find_gait_continued(c, math.radians(HOME_SLOPE_DEG[c]), config, perturbation_trials=0).state
              for c in (1, 2)}
    C = np.repeat([1, 2], len(slopes))
    S = np.tile(slopes, 2)
    X0 = np.array([starts[c] for c in C])
    final, alive, _ = constant_slope_walks(X0, np.deg2rad(S), C, steps, config)
    meta = [{"controller": int(c), "slope_deg": float(s)} for c, s, a in zip(C, S, alive) if a]
    return final[alive], meta
