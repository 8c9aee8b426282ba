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
A tiny but real policy table for tests and demos (metastable.policy_table's format).

Mesh states are the pre-impact states of a short walk of the real step map from a gait; the
choice is a slope threshold (zeta_1 below ``threshold_deg``, zeta_2 from it on), i.e. the paper's
simple switching policy zeta_s(gamma*) on this mesh. It is written with
``metastable.policy_table.save_policy_table``; nothing here decides anything at run time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def walk_states(
    n: int = 60,
    controller: int = 1,
    gait_slope_deg: float = -2.0,
    mean_deg: float = -1.5,
    sigma_deg: float = 1.0,
    seed: int = 0,
    config=None,
) -> np.ndarray:
    """Return the pre-impact states ``controller`` visits on random slopes (restarts on falls)."""
    from metastable import online

    x0 = online.gait_initial_state(controller, gait_slope_deg, config)
    sess = online.SimulatorSession(x0, config, max_steps=n, max_falls=10 * n)
    terrain = online.TerrainStream(mean_deg, sigma_deg, seed)
    out = []
    while not sess.finished:
        cur = sess.current
        out.append(cur.state.copy())
        sess.apply(controller, terrain.sample(cur.global_step).slope_rad)
    return np.unique(np.array(out), axis=0)


def make_threshold_table(
    path,
    *,
    threshold_deg: float = 0.0,
    n_states: int = 60,
    d_max: float = 0.05,
    mean_deg: float = -1.5,
    sigma_deg: float = 1.0,
    config=None,
) -> Path:
    from metastable import terrain
    from metastable.config import DEFAULT_CONFIG
    from metastable.io.policy_table import save_policy_table

    config = config or DEFAULT_CONFIG
    states = np.vstack(
        [
            walk_states(n_states, 1, -2.0, mean_deg, sigma_deg, 0, config),
            walk_states(max(5, n_states // 4), 2, 2.0, 2.0, sigma_deg, 1, config),
        ]
    )
    n = states.shape[0]
    spread = states.std(axis=0)
    weights_r = np.where(spread > 1e-9, spread, 1.0)  # R of eq. 15: d = sum(((x - p) / r)^2)
    choice = np.where(terrain.SLOPES_DEG < threshold_deg, 1, 2).astype(np.int8)
    choice = np.broadcast_to(choice, (n, terrain.SLOPES_DEG.size)).copy()
    meta = {
        "policy_kind": f"simple threshold {threshold_deg:g} deg (test table)",
        "mean_deg": mean_deg,
        "sigma_deg": sigma_deg,
        "d_max": d_max,
    }
    return save_policy_table(Path(path), states, weights_r, choice, meta, config)


def make_two_step_table(
    path,
    *,
    threshold_deg: float = 0.0,
    n_states: int = 60,
    d_max: float = 0.05,
    mean_deg: float = -1.5,
    sigma_deg: float = 1.0,
    config=None,
) -> Path:
    """
    Write a tiny two-step table (format version 2) on the mesh of :func:`make_threshold_table`.

    The choice is zeta_1 when the mean of the two coming slopes, (gamma[n] + gamma[n+1]) / 2, is
    below ``threshold_deg``, else zeta_2: it reads both slopes, as a two-step lookahead does.
    """
    from metastable import terrain
    from metastable.io.policy_table import load_policy_table, save_policy_table

    one = load_policy_table(make_threshold_table(
        Path(path).with_suffix('.one-step.npz'), threshold_deg=threshold_deg, n_states=n_states,
        d_max=d_max, mean_deg=mean_deg, sigma_deg=sigma_deg, config=config))
    s = terrain.SLOPES_DEG
    both = (s[:, None] + s[None, :]) / 2
    choice = np.where(both < threshold_deg, 1, 2).astype(np.int8)
    choice = np.broadcast_to(choice, (len(one),) + choice.shape).copy()
    meta = dict(one.metadata)
    meta['policy_kind'] = f'two-step threshold {threshold_deg:g} deg on the mean slope (test)'
    from metastable.config import ModelConfig

    return save_policy_table(Path(path), one.mesh_states, one.weights_r, choice, meta,
                             ModelConfig.from_dict(one.metadata['model_config']))
