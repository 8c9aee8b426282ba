"""identify --fit: the objective, resumable results, candidate readings (issue F)."""

import json

import pytest

from metastable.config import PARAMETER_SETS, ModelConfig
from metastable.analysis.identify import (candidate_key, default_fit_candidates, fit, inertia_about_joint, load_fit_results,
                                 objective, published_readings)


def _fake_eval(calls):
    def ev(changes, runs, seed, max_steps, facts=("flat_gaits", "initial_set", "table3")):
        calls.append((candidate_key(changes), facts))
        c = changes.get("params", {}).get("c_tibia", 0.24)
        res = {"flat_gaits": 0.0 if c < 0.2 else 2.0}
        if "table3" in facts:
            res["table3"] = [abs(c - 0.15) * 10 + (c > 0.15) * 0.1] * 5
            res["initial_set"] = 0.0
        return {"changes": changes, "residuals": res, "objective": objective(res)}
    return ev


def test_fit_resumes_from_its_saved_results(tmp_path):
    cands = [{"params": {"c_tibia": v}} for v in (0.12, 0.16, 0.22, 0.18)]
    path = tmp_path / "fit.jsonl"
    calls = []
    ev = _fake_eval(calls)

    def interrupted(*args, **kwargs):
        if len([c for c in calls if "table3" in c[1]]) >= 2:
            raise KeyboardInterrupt
        return ev(*args, **kwargs)

    with pytest.raises(KeyboardInterrupt):
        fit(cands, path, evaluate=interrupted, progress=False)
    saved = load_fit_results(path)
    assert [candidate_key(r["changes"]) for r in saved] == [candidate_key(c) for c in cands[:2]]
    path.write_text(path.read_text() + '{"torn": ')          # a torn last line is ignored
    calls.clear()
    best = fit(cands, path, evaluate=ev, progress=False)
    assert {c[0] for c in calls} == {candidate_key(c) for c in cands[2:]}   # only the missing ones
    assert [r["changes"]["params"]["c_tibia"] for r in best][:3] == [0.16, 0.12, 0.18]
    # the screen: a candidate without valid flat gaits is not walked
    screened = [r for r in best if r.get("screened_out")]
    assert [r["changes"]["params"]["c_tibia"] for r in screened] == [0.22]


def test_objective_weights_and_tolerances():
    assert objective({"flat_gaits": 0.0, "initial_set": 0.05, "table3": [0.1] * 5}) == 0.0
    assert objective({"flat_gaits": 1.0}) == 4.0
    assert objective({"table3": [1.2, 0.2, 0.2, 0.2, 0.2]}) == pytest.approx(0.2)


def test_readings_are_physical_and_valid_configs():
    p = PARAMETER_SETS["rabbit"]
    r = published_readings()
    assert r["com_tibia_from_distal"] == {"c_tibia": pytest.approx(p["L_tibia"] - p["c_tibia"])}
    j = inertia_about_joint({})
    assert j["I_femur"] == pytest.approx(p["I_femur"] - p["m_femur"] * p["c_femur"] ** 2)
    for c in default_fit_candidates():
        try:
            ModelConfig(**c)
        except ValueError as exc:   # readings about the joint can give negative inertias: named, not silent
            assert "must be positive" in str(exc)
    keys = [candidate_key(c) for c in default_fit_candidates()]
    assert len(keys) == len(set(keys)) and json.loads(keys[0]) == {}
