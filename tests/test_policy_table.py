"""Policy-table files: round trip, nearest-state lookup, clear errors."""

import json

import numpy as np
import pytest

from metastable import terrain
from metastable.config import DEFAULT_CONFIG, ModelConfig
from metastable.io.policy_table import PolicyTableError, load_policy_table, save_policy_table

RNG = np.random.default_rng(3)
STATES = RNG.normal(0, 1, (50, 10))
R = RNG.uniform(0.5, 2.0, 10)
CHOICE = RNG.integers(1, 3, (50, 81)).astype(np.int8)


@pytest.fixture
def table_path(tmp_path):
    return save_policy_table(tmp_path / "t.npz", STATES, R, CHOICE,
                             {"policy_kind": "test", "mean_deg": 0.0, "sigma_deg": 1.0, "d_max": 0.5})


def test_round_trip_and_metadata(table_path):
    t = load_policy_table(table_path, expected_model_hash=DEFAULT_CONFIG.model_hash())
    np.testing.assert_array_equal(t.mesh_states, STATES)
    np.testing.assert_array_equal(t.choice, CHOICE)
    m = t.metadata
    assert m["format_version"] == 1 and m["mesh_size"] == 50 and m["policy_kind"] == "test" and m["d_max"] == 0.5
    assert m["model_config"]["mu"] == 0.6 and len(m["model_hash"]) == 16
    with np.load(table_path, allow_pickle=False) as z:  # no pickle needed
        assert set(z.files) == {"mesh_states", "weights_r", "slopes_deg", "choice", "metadata_json"}


def test_choose_is_the_weighted_nearest_state(table_path):
    t = load_policy_table(table_path)
    for _ in range(20):
        x = RNG.normal(0, 1, 10)
        s = float(RNG.uniform(-10, 10))
        c, d, i = t.choose(x, s)
        dist = (((STATES - x) / R) ** 2).sum(axis=1)
        assert i == int(np.argmin(dist)) and d == pytest.approx(dist.min())
        assert c == CHOICE[i, terrain.slope_index(s)]
    X = RNG.normal(0, 1, (7, 10))
    S = RNG.uniform(-10, 10, 7)
    cs, ds, idx = t.choose_batch(X, S)
    assert [t.choose(x, s)[0] for x, s in zip(X, S)] == cs.tolist()


def test_a_table_loaded_without_its_index_builds_it_at_the_first_lookup(table_path):
    """build_index=False (the runner only checks the table): same answers, the KD-tree built once,
    at the first lookup; a corrupt file is refused all the same."""
    eager, lazy = load_policy_table(table_path), load_policy_table(table_path, build_index=False)
    assert eager._kdtree is not None and lazy._kdtree is None
    X = RNG.normal(0, 1, (9, 10))
    S = RNG.uniform(-10, 10, 9)
    assert [lazy.choose(x, s) for x, s in zip(X, S)] == [eager.choose(x, s) for x, s in zip(X, S)]
    tree = lazy._kdtree
    assert tree is not None
    lazy.choose_batch(X, S)
    assert lazy._kdtree is tree
    bad = table_path.parent / "bad.npz"
    bad.write_bytes(table_path.read_bytes()[:100])
    with pytest.raises(PolicyTableError, match="truncated or corrupt"):
        load_policy_table(bad, build_index=False)


def test_slope_index_of_one_slope_is_the_array_rule():
    """The scalar path of slope_index (one decision) gives the array path's index, ties included."""
    rng = np.random.default_rng(0)
    grid = terrain.SLOPES_DEG
    values = np.concatenate([rng.uniform(-12, 12, 2000), grid, grid + 0.125, grid - 0.125,
                             [-10.0, 10.0, -1e9, 1e9, 0.0, -0.0, 1e-300]])
    idx = terrain.slope_index(values)
    for v, i in zip(values.tolist(), idx.tolist()):
        j = terrain.slope_index(v)
        assert type(j) is int and j == i
        assert terrain.slope_index(np.float64(v)) == i
    assert terrain.slope_index(np.float32(0.25)) == terrain.slope_index(0.25)


def test_choose_rejects_bad_input(table_path):
    t = load_policy_table(table_path)
    with pytest.raises(ValueError, match="10 values"):
        t.choose(np.zeros(9), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        t.choose(np.full(10, np.nan), 0.0)
    with pytest.raises(ValueError, match="outside the slope set"):
        t.choose(np.zeros(10), 12.0)


def test_bad_files_give_errors_naming_file_and_problem(table_path, tmp_path):
    with pytest.raises(PolicyTableError, match="missing.npz does not exist"):
        load_policy_table(tmp_path / "missing.npz")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(table_path.read_bytes()[:200])
    with pytest.raises(PolicyTableError, match="trunc.npz is truncated or corrupt"):
        load_policy_table(trunc)
    with pytest.raises(PolicyTableError, match="built for model"):
        load_policy_table(table_path, expected_model_hash=ModelConfig(mu=0.8).model_hash())
    z = dict(np.load(table_path))
    meta = json.loads(str(z["metadata_json"]))
    meta["format_version"] = 3
    np.savez(tmp_path / "v3.npz", **{**z, "metadata_json": np.array(json.dumps(meta))})
    with pytest.raises(PolicyTableError, match="format version 3, this library reads versions 1, 2"):
        load_policy_table(tmp_path / "v3.npz")
    meta["format_version"] = 1   # a version-1 file cannot hold a two-step table
    np.savez(tmp_path / "v1x2.npz", **{**z, "metadata_json": np.array(json.dumps(meta)),
                                        "choice": np.ones((50, 81, 81), np.int8)})
    with pytest.raises(PolicyTableError, match=r"choice must have shape \(50, 81\), got \(50, 81, 81\)"):
        load_policy_table(tmp_path / "v1x2.npz")
    np.savez(tmp_path / "c3.npz", **{**z, "choice": np.full((50, 81), 3, np.int8)})
    with pytest.raises(PolicyTableError, match="choice values must be 1 or 2"):
        load_policy_table(tmp_path / "c3.npz")
    np.savez(tmp_path / "shape.npz", **{**z, "mesh_states": STATES[:, :9]})
    with pytest.raises(PolicyTableError, match=r"shape \(N, 10\)"):
        load_policy_table(tmp_path / "shape.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(PolicyTableError, match="text.npz"):
        load_policy_table(tmp_path / "text.npz")


def test_save_validates(tmp_path):
    with pytest.raises(PolicyTableError, match="choice must have shape"):
        save_policy_table(tmp_path / "x.npz", STATES, R, CHOICE[:, :80])
    with pytest.raises(PolicyTableError, match="weights_r"):
        save_policy_table(tmp_path / "x.npz", STATES, -R, CHOICE)


def test_committed_default_policy_holds_only_walking_postures():
    """Issue V: every mesh state behind policies/default.npz satisfies the posture and joint-range
    conditions of the model the table was built for."""
    from metastable.config import ModelConfig
    from metastable.online import default_policy_path
    from metastable.dynamics.step import FAILURE_REASONS, posture_failures

    t = load_policy_table(default_policy_path())
    cfg = ModelConfig.from_dict(t.metadata["model_config"])
    codes = posture_failures(t.mesh_states, cfg)
    bad = {FAILURE_REASONS[c]: int((codes == c).sum()) for c in set(codes.tolist()) if c}
    assert not bad, f"{len(t)} mesh states, fallen ones: {bad}"


def test_two_step_tables_are_version_2_and_look_the_next_slope_up(tmp_path):
    choice = np.ones((50, 81, 81), np.int8)
    choice[:, 40, 60:] = 2                      # flat now, steep uphill next: controller 2
    p = save_policy_table(tmp_path / "two.npz", STATES, np.ones(10), choice, {"policy_kind": "two-step"})
    t = load_policy_table(p)
    assert t.metadata["format_version"] == 2 and t.metadata["lookahead_steps"] == 2 and t.lookahead_steps == 2
    x = STATES[3]
    assert t.choose(x, 0.0, 6.0)[0] == 2 and t.choose(x, 0.0, -6.0)[0] == 1 and t.choose(x, 1.0, 6.0)[0] == 1
    ctrl, _, _ = t.choose_batch(STATES[:3], [0.0, 0.0, 0.0], [6.0, 4.8, -1.0])
    assert ctrl.tolist() == [2, 1, 1]
    with pytest.raises(ValueError, match="next step's slope is needed"):
        t.choose(x, 0.0)
    with pytest.raises(ValueError, match="next slope 12 deg is outside the slope set"):
        t.choose(x, 0.0, 12.0)
    one = load_policy_table(save_policy_table(tmp_path / "one.npz", STATES, np.ones(10), choice[:, :, 0]))
    assert one.metadata["format_version"] == 1 and one.lookahead_steps == 1
    assert one.choose(x, 0.0, 6.0) == one.choose(x, 0.0)     # a one-step table ignores the next slope
