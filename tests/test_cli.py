"""The metastable command line: JSON outputs and one-line errors."""

import json
import subprocess
import sys

import pytest

from metastable.cli import main

G1 = "2.8265,3.6657,-0.0071,-0.3684,-0.0705,-2.291,-0.7284,0.0705,0.0376,0.38"


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_step_prints_one_json_object(capsys):
    rc, out, _ = run(capsys, "step", "--state", G1, "--slope-deg", "-2", "--controller", "1")
    assert rc == 0
    d = json.loads(out)
    assert set(d) == {"failed", "reason", "next_state", "duration_s", "step_length_m"}
    assert d["failed"] is False and d["reason"] is None and len(d["next_state"]) == 10
    assert 0.4 < d["duration_s"] < 0.7 and 0.4 < d["step_length_m"] < 0.6


def test_step_trajectory_has_every_sample(capsys):
    rc, out, _ = run(capsys, "step", "--state", G1, "--slope-deg", "-2", "--controller", "1", "--trajectory")
    d = json.loads(out)
    tr = d["trajectory"]
    assert set(tr) == {"t", "q", "dq", "ddq", "u", "grf"} and len(d["post_impact_state"]) == 10
    n = len(tr["t"])
    assert n > 500 and all(len(tr[k]) == n for k in tr) and len(tr["u"][0]) == 4 and len(tr["grf"][0]) == 2


def test_step_failure_reports_reason(capsys):
    rc, out, _ = run(capsys, "step", "--state", G1, "--slope-deg", "-2", "--controller", "1", "--config", "/nonexistent.json")
    assert rc == 2
    rc, out, _ = run(capsys, "step", "--state", G1.replace("-2.291", "0.0"), "--slope-deg", "-2", "--controller", "1")
    d = json.loads(out)
    assert rc == 0 and d["failed"] is True and isinstance(d["reason"], str) and d["next_state"] is None


@pytest.mark.parametrize("argv,msg", [
    (["--state", "1,2,3"], "10 values"),
    (["--state", G1.replace("0.38", "nan")], "non-finite"),
    (["--state", G1.replace("0.38", "abc")], "comma-separated numbers"),
    (["--state", G1, "--controller", "3"], "unknown controller"),
    (["--state", G1, "--slope-deg", "12"], "outside the slope set"),
])
def test_step_bad_input_exits_nonzero_with_one_line(capsys, argv, msg):
    base = {"--slope-deg": "0", "--controller": "1"}
    args = list(argv)
    for k, v in base.items():
        if k not in args:
            args += [k, v]
    rc, out, err = run(capsys, "step", *args)
    assert rc == 2 and out == "" and msg in err and err.count("\n") == 1


def test_step_jsonl_keeps_order_and_reports_bad_lines(tmp_path, capsys):
    good = {"state": [float(v) for v in G1.split(",")], "slope_deg": -2, "controller": 1}
    lines = [json.dumps(good), "{not json", json.dumps({**good, "controller": 5}),
             json.dumps({**good, "slope_deg": 30}), json.dumps({**good, "state": good["state"][:4]}),
             json.dumps({**good, "slope_deg": -1.5})]
    f = tmp_path / "req.jsonl"
    f.write_text("\n".join(lines) + "\n")
    rc, out, _ = run(capsys, "step", "--jsonl", str(f))
    rows = [json.loads(x) for x in out.splitlines()]
    assert rc == 2 and len(rows) == 6  # non-zero: some lines failed (issue 12)
    assert rows[0]["failed"] is False and rows[5]["failed"] is False
    assert rows[0]["next_state"] != rows[5]["next_state"]
    assert "malformed JSON" in rows[1]["error"] and rows[1]["line"] == 2
    assert "unknown controller" in rows[2]["error"]
    assert "outside the slope set" in rows[3]["error"]
    assert "10 values" in rows[4]["error"]


def test_step_jsonl_from_stdin():
    good = {"state": [float(v) for v in G1.split(",")], "slope_deg": -2, "controller": 1}
    p = subprocess.run([sys.executable, "-m", "metastable.cli", "step", "--jsonl", "-"], input=json.dumps(good) + "\n",
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and json.loads(p.stdout)["failed"] is False


def test_gait_command(capsys):
    rc, out, _ = run(capsys, "gait", "--controller", "2", "--slope-deg", "2")
    d = json.loads(out)
    assert rc == 0 and d["stable"] is True and len(d["state"]) == 10
    for k in ("step_length_m", "step_time_s", "speed_mps", "eigenvalues"):
        assert k in d
    assert max(d["eigenvalues"]) < 1


def test_walk_command_is_reproducible(capsys):
    argv = ["walk", "--controller", "1", "--mean-deg", "-2", "--sigma-deg", "2", "--runs", "4", "--seed", "3",
            "--max-steps", "30", "--no-progress"]
    rc, out, _ = run(capsys, *argv)
    rc2, out2, _ = run(capsys, *argv)
    d = json.loads(out)
    assert rc == 0 and out == out2
    assert d["runs"] == 4 and 1 <= d["mean_steps"] <= 30 and 0 <= d["censored"] <= 4 and "std_steps" in d


def test_walk_rejects_unknown_controller(capsys):
    rc, _, err = run(capsys, "walk", "--controller", "3", "--mean-deg", "0", "--sigma-deg", "1")
    assert rc == 2 and "unknown controller" in err


def test_every_command_has_help():
    for cmd in ("step", "gait", "walk", "identify", "precompile"):
        p = subprocess.run([sys.executable, "-m", "metastable.cli", cmd, "--help"], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and "usage: metastable " + cmd in p.stdout


def test_precompile_loads_the_walk_kernels_and_marks_the_cache(capsys):
    """What setup.sh runs once per source change (fast here: the suite's kernels are in the cache)."""
    import os
    from pathlib import Path

    from metastable import walk_kernels_marker

    rc, out, _ = run(capsys, "precompile")
    d = json.loads(out)
    assert rc == 0 and d["numba_cache"] == os.environ["NUMBA_CACHE_DIR"]
    assert d["marker"] == walk_kernels_marker() and Path(d["marker"]).is_file()
    assert Path(d["marker"]).parent == Path(d["numba_cache"])
    assert all(d[k] >= 0 for k in ("start_gait_s", "step_map_s", "motion_sampler_s", "total_s"))


def test_precompile_names_a_bad_policy_table(capsys, tmp_path):
    rc, _, err = run(capsys, "precompile", "--policy", str(tmp_path / "missing.npz"))
    assert rc == 2 and "missing.npz" in err and "does not exist" in err
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    rc, _, err = run(capsys, "precompile", "--policy", str(tmp_path / "bad.npz"))
    assert rc == 2 and "bad.npz" in err
