"""ModelConfig: per-parameter overrides (issue F) and posture options (issue V)."""

import json
import math

import numpy as np
import pytest

from metastable.config import DEFAULT_CONFIG, PARAMETER_SETS, ModelConfig
from metastable.dynamics.model import model_arrays
from metastable.dynamics.step import step_batch

RABBIT = ModelConfig(parameter_set="rabbit")
G1 = np.array([2.8265, 3.6657, -0.0071, -0.3684, -0.0705, -2.291, -0.7284, 0.0705, 0.0376, 0.38])


def test_override_replaces_one_parameter_and_changes_the_hash():
    cfg = ModelConfig(parameter_set="rabbit", params={"c_tibia": 0.18})
    assert cfg.link_parameters["c_tibia"] == 0.18
    assert all(cfg.link_parameters[k] == v for k, v in PARAMETER_SETS["rabbit"].items() if k != "c_tibia")
    assert cfg.model_hash() != RABBIT.model_hash()
    assert ModelConfig(parameter_set="rabbit", params={"c_tibia": 0.17}).model_hash() != cfg.model_hash()
    assert not np.array_equal(model_arrays(cfg), model_arrays(RABBIT))


def test_default_set_is_the_published_set_with_the_tibia_read_from_the_foot():
    assert DEFAULT_CONFIG.parameter_set == "rabbit_tibia_distal"
    p = PARAMETER_SETS["rabbit"]
    same = ModelConfig(parameter_set="rabbit", params={"c_tibia": round(p["L_tibia"] - p["c_tibia"], 12)})
    assert np.array_equal(model_arrays(same), model_arrays(DEFAULT_CONFIG))


def test_override_round_trips_through_json_and_is_order_free():
    cfg = ModelConfig(params={"c_tibia": 0.16, "I_femur": 0.4}, hip_range_deg=(140.0, 300.0))
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["params"] == {"I_femur": 0.4, "c_tibia": 0.16}
    back = ModelConfig.from_dict(d)
    assert back == cfg and back.model_hash() == cfg.model_hash()
    assert ModelConfig(params={"I_femur": 0.4, "c_tibia": 0.16}).model_hash() == \
        ModelConfig(params=(("c_tibia", 0.16), ("I_femur", 0.4))).model_hash()


def test_override_equal_to_the_base_value_leaves_the_map_bit_identical():
    same = ModelConfig(params={"c_tibia": PARAMETER_SETS["rabbit_tibia_distal"]["c_tibia"], "m_torso": 12.0})
    assert np.array_equal(model_arrays(same), model_arrays(DEFAULT_CONFIG))
    X = np.tile(G1, (6, 1))
    X[:, 5:] += np.linspace(-0.02, 0.02, 6)[:, None]
    a = step_batch(X, np.deg2rad(np.linspace(-2, 2, 6)), [1, 2, 1, 2, 1, 2])
    b = step_batch(X, np.deg2rad(np.linspace(-2, 2, 6)), [1, 2, 1, 2, 1, 2], same)
    for u, v in zip(a, b):
        assert np.array_equal(u, v, equal_nan=True)


@pytest.mark.parametrize("params,match", [
    ({"c_knee": 0.1}, "unknown physical parameter 'c_knee'"),
    ({"m_torso": -1.0}, "m_torso = -1: the torso's mass must be positive"),
    ({"L_femur": 0.0}, "L_femur = 0: the femur's length must be positive"),
    ({"I_tibia": -0.2}, "I_tibia = -0.2: the tibia's inertia must be positive"),
    ({"c_tibia": 0.45}, "c_tibia = 0.45 m puts the tibia's COM outside its link"),
    ({"c_femur": float("nan")}, "must be a finite number"),
    ({"c_femur": True}, "must be a finite number"),
    ({"c_femur": "0.1"}, "must be a finite number"),
])
def test_bad_overrides_are_rejected_with_the_name(params, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(params=params)


@pytest.mark.parametrize("changes,match", [
    ({"torso_limit_deg": 120.0}, "at most horizontal"),
    ({"knee_hyperextension_deg": -1.0}, "knee_hyperextension_deg"),
    ({"hip_range_deg": (200.0, 300.0)}, "hip_range_deg"),
    ({"hip_range_deg": "wide"}, "hip_range_deg"),
    ({"hip_min_height_m": math.inf}, "hip_min_height_m"),
])
def test_bad_posture_options_are_rejected(changes, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**changes)


def test_config_file_with_overrides(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"parameter_set": "rabbit", "params": {"c_tibia": 0.16}}))
    assert ModelConfig.from_file(p) == ModelConfig(parameter_set="rabbit", params={"c_tibia": 0.16})
