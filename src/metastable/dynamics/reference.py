"""Reference step map with scipy's adaptive RK45 (``solve_ivp``): slow, independent integrator.

It integrates the same model (same impact, sampled controller with the same hold intervals and
the same exactly located reference switch) with ``scipy.integrate.solve_ivp`` (RK45, event
location on the guard) instead of the compiled fixed-step RK4 of :mod:`metastable.step`. Used by
tests and by ``benchmarks/bench_step.py`` to check accuracy and to measure the speed-up.
Friction and body-contact checks are not repeated here: it is meant for successful steps.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.dynamics.control import control_torques, validate_controller
from metastable.dynamics.model import forward_dynamics, impact, points, relabel


def reference_step(pre_impact_state, slope_rad, controller, config: ModelConfig = DEFAULT_CONFIG,
                   rtol: float = 1e-9, atol: float = 1e-12):
    """Next pre-impact state and impact time by solve_ivp (RK45). Returns (next_state, t_impact, n_rhs)."""
    c = validate_controller(controller)
    x = np.asarray(pre_impact_state, dtype=float)
    dq_plus, _, _ = impact(x, config)
    y = relabel(np.concatenate([x[:5], dq_plus]))
    sg, cg = math.sin(slope_rad), math.cos(slope_rad)
    rule_walking = config.phase_rule == "walking"

    def phase_one(y):
        th1 = y[0] + y[4]
        return th1 > math.pi if rule_walking else th1 <= math.pi

    counter = [0]

    def guard(t, y, u):
        f = points(y[:5], config)["foot2"]
        if f[0] <= 0.0:
            return 1.0  # behind the stance foot: not an impact (scuffing is not checked here)
        return -sg * f[0] + cg * f[1]

    guard.terminal = True
    guard.direction = -1

    def switch(t, y, u):
        return y[0] + y[4] - math.pi

    switch.terminal = True

    def rhs(t, y, u):
        counter[0] += 1
        return np.concatenate([y[5:], forward_dynamics(y[:5], y[5:], u, config)])

    t = 0.0
    k = 0
    p1 = phase_one(y)
    while t < config.max_step_time:
        t_end = (k + 1) * config.control_dt
        u = control_torques(y, c, config, phase_one=p1)
        # only a crossing that leaves the current phase counts (theta_1 > pi is phase one under
        # the walking rule), so that restarting on the switch point does not re-trigger it
        leaving_down = p1 if rule_walking else not p1
        switch.direction = -1 if leaving_down else 1
        sol = solve_ivp(rhs, (t, t_end), y, method="RK45", rtol=rtol, atol=atol, events=(guard, switch), args=(u,))
        if sol.t_events[0].size:
            return sol.y_events[0][0], float(sol.t_events[0][0]), counter[0]
        if sol.t_events[1].size:
            t = float(sol.t_events[1][0])
            y = sol.y_events[1][0]
            p1 = not p1
            continue
        t = t_end
        y = sol.y[:, -1]
        k += 1
    raise RuntimeError("reference step: no impact within max_step_time")
