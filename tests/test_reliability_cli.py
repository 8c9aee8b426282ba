"""Issue 12 (reliability) at the command line: every bad input, unusable path and failing disk is
exit status 2 with one line naming the problem, never a traceback; ``step --jsonl`` answers every
line on its own and streams."""

import errno
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from metastable.io import safeio
from metastable.cli import main
from metastable.analysis.mesh import build_mesh, save_mesh

G1 = "2.8265,3.6657,-0.0071,-0.3684,-0.0705,-2.291,-0.7284,0.0705,0.0376,0.38"
GOOD = {"state": [float(v) for v in G1.split(",")], "slope_deg": -2, "controller": 1}


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc, err, code=2):
    """The contract of every failing command: the code, one line on stderr, no traceback."""
    assert rc == code, err
    assert err.count("\n") == 1 and "Traceback" not in err, err


def _fake_step(X, slopes, ctrls, config):
    X = np.asarray(X)
    nxt = 0.5 * X + np.outer(np.degrees(np.asarray(slopes)) / 10.0, np.linspace(0.5, 1.0, 10))
    bad = np.abs(nxt[:, 0]) > 0.25
    nxt[bad] = np.nan
    return nxt, np.where(bad, 2, 0).astype(np.int8), np.full(len(X), 0.6), np.zeros(len(X))


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory):
    m = build_mesh(np.zeros((1, 10)), np.full(10, 0.1), 0.5, step_fn=_fake_step, progress=False)
    return save_mesh(tmp_path_factory.mktemp("mesh") / "mesh.npz", m)


# ----------------------------------------------------------------------------- defect 3: step --jsonl

def test_jsonl_every_line_gets_its_own_answer_and_rc_is_nonzero(tmp_path, capsys):
    good = json.dumps(GOOD).encode()
    lines = [
        good,
        json.dumps({**GOOD, "slope_deg": int("9" * 401)}).encode(),     # 401-digit integer: OverflowError before
        b"[" * 100_000 + b"]" * 100_000,                                  # RecursionError before
        b'{"state": [\xff\xfe], "slope_deg": 0, "controller": 1}',        # invalid UTF-8: killed the batch before
        json.dumps({**GOOD, "controller": True}).encode(),                # a bool is not a controller
        json.dumps({**GOOD, "state": [1e308 * 10 if False else 1e300] * 10}).encode(),
        good,
    ]
    f = tmp_path / "req.jsonl"
    f.write_bytes(b"\n".join(lines) + b"\n")
    rc, out, err = run(capsys, "step", "--jsonl", str(f))
    rows = [json.loads(x) for x in out.splitlines()]
    assert len(rows) == len(lines), out
    assert rows[0]["failed"] is False and rows[-1] == rows[0]
    errors = {r["line"]: r["error"] for r in rows if "error" in r}
    assert sorted(errors) == [2, 3, 4, 5]
    assert "slope" in errors[2] and "nested too deeply" in errors[3] and "UTF-8" in errors[4]
    assert "unknown controller True" in errors[5]
    assert "failed" in rows[5]  # a finite (if absurd) state is a valid request: the step map answers
    assert rc == 2 and err == ""


def test_jsonl_all_good_lines_exit_zero(tmp_path, capsys):
    f = tmp_path / "req.jsonl"
    f.write_text(json.dumps(GOOD) + "\n\n" + json.dumps({**GOOD, "controller": 2}) + "\n")
    rc, out, _ = run(capsys, "step", "--jsonl", str(f))
    assert rc == 0 and len(out.splitlines()) == 2


def test_jsonl_u2028_inside_a_string_does_not_split_the_line(tmp_path, capsys):
    line = json.dumps({**GOOD, "note": "a\u2028b"}, ensure_ascii=False)
    f = tmp_path / "req.jsonl"
    f.write_text(line + "\n", encoding="utf-8")
    rc, out, _ = run(capsys, "step", "--jsonl", str(f))
    rows = [json.loads(x) for x in out.splitlines()]
    assert rc == 0 and len(rows) == 1 and rows[0]["failed"] is False


def _readline(stream, timeout=120.0) -> bytes:
    """One line of a child's stdout, or AssertionError after ``timeout`` (a batch that waits for
    EOF would otherwise hang the test)."""
    import select

    end = time.monotonic() + timeout
    buf = b""
    while not buf.endswith(b"\n"):
        left = end - time.monotonic()
        assert left > 0, f"no answer line within {timeout:g} s (output waits for EOF?)"
        ready, _, _ = select.select([stream], [], [], left)
        if ready:
            c = os.read(stream.fileno(), 1)
            assert c, "the child closed its output"
            buf += c
    return buf


def test_jsonl_streams_answers_as_lines_arrive():
    p = subprocess.Popen([sys.executable, "-m", "metastable.cli", "step", "--jsonl", "-"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        p.stdin.write((json.dumps(GOOD) + "\n").encode())
        p.stdin.flush()
        first = _readline(p.stdout)  # must come before stdin is closed
        assert json.loads(first)["failed"] is False
        p.stdin.write(b"not json\n")
        p.stdin.flush()
        second = json.loads(_readline(p.stdout, 30))
        assert second == {"line": 2, "error": second["error"]} and "malformed JSON" in second["error"]
        p.stdin.close()
        assert p.wait(120) == 2
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# ----------------------------------------------------------------------------- defect 5: bad numbers

@pytest.mark.parametrize("argv,msg", [
    (["mfpt", "--policy", "simple:abc"], "threshold of simple:G"),
    (["mfpt", "--policy", "avoid:1e999"], "threshold of avoid:G"),
    (["mfpt", "--policy", "1", "--sigma-deg", "0"], "--sigma-deg must be > 0"),
    (["mfpt", "--policy", "1", "--mean-deg", "nan"], "finite number"),
    (["mfpt", "--policy", "1", "--mean-deg", "40"], "--mean-deg must be within"),
    (["mfpt", "--policy", "1", "--walkers", "-5"], "--walkers must be >= 0"),
    (["policy", "--kind", "1", "--sigma-deg", "-1", "--out", "OUT"], "--sigma-deg must be > 0"),
])
def test_bad_numbers_are_one_line_rc2(mesh_file, capsys, tmp_path, argv, msg):
    argv = [a.replace("OUT", str(tmp_path / "t.npz")) for a in argv]
    rc, out, err = run(capsys, argv[0], "--mesh", str(mesh_file), *argv[1:])
    one_line_error(rc, err)
    assert msg in err and out == ""


@pytest.mark.parametrize("content", ["{}", "[]", '{"rows": 3}', '[{"rows": [{"mean_steps": "x"}]}]', "\xff"])
def test_report_simulation_file_of_the_wrong_shape(mesh_file, capsys, tmp_path, content):
    f = tmp_path / "sim.json"
    f.write_bytes(content.encode("latin-1"))
    rc, _, err = run(capsys, "report", "--mesh", str(mesh_file), "--out", str(tmp_path / "rep"), "--simulation", str(f))
    one_line_error(rc, err)
    assert "--simulation" in err


def test_mesh_whose_metadata_is_not_an_object(mesh_file, capsys, tmp_path):
    z = dict(np.load(mesh_file))
    z["metadata_json"] = np.array("[1, 2]")
    bad = tmp_path / "m.npz"
    np.savez(bad, **z)
    rc, _, err = run(capsys, "mfpt", "--mesh", str(bad), "--policy", "1")
    one_line_error(rc, err)
    assert str(bad) in err


def test_config_naming_a_directory_or_a_binary_file(mesh_file, capsys, tmp_path):
    rc, _, err = run(capsys, "mfpt", "--mesh", str(mesh_file), "--policy", "1", "--config", str(tmp_path))
    one_line_error(rc, err)
    assert "is a directory" in err
    binary = tmp_path / "cfg.bin"
    binary.write_bytes(bytes(range(256)))
    rc, _, err = run(capsys, "step", "--state", G1, "--slope-deg", "0", "--controller", "1", "--config", str(binary))
    one_line_error(rc, err)
    assert str(binary) in err  # defect 10: the message names the file


# ----------------------------------------------------------------------------- defects 6, 7: outputs

def test_policy_out_refuses_a_directory_a_device_and_a_missing_folder(mesh_file, capsys, tmp_path):
    for out, msg in ((str(tmp_path), "is a directory"), ("/dev/full", "not a regular file"),
                     (str(tmp_path) + "/", "is a directory"),
                     (str(tmp_path / "missing" / "t.npz"), "does not exist")):
        rc, _, err = run(capsys, "policy", "--mesh", str(mesh_file), "--kind", "1", "--out", out)
        one_line_error(rc, err)
        assert msg in err
    assert not (tmp_path / "missing").exists()
    assert not os.path.exists(str(tmp_path) + ".npz")
    rc, out, _ = run(capsys, "policy", "--mesh", str(mesh_file), "--kind", "1", "--out", str(tmp_path / "t"))
    assert rc == 0 and json.loads(out)["policy_table"] == str(tmp_path / "t.npz")  # the documented suffix rule


def test_existing_file_as_a_folder(mesh_file, capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = run(capsys, "report", "--mesh", str(mesh_file), "--out", str(f))
    one_line_error(rc, err)
    rc, _, err = run(capsys, "mesh", "--d-max", "1", "--out", str(f / "sub"))
    one_line_error(rc, err)
    assert "is not a folder" in err


def test_full_disk_during_a_command_is_one_line(mesh_file, capsys, tmp_path, monkeypatch):
    import metastable.analysis.report as report

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "rep" / "report.md"))

    monkeypatch.setattr(report, "write_report", full)
    monkeypatch.setattr(report, "table3", lambda *a, **k: [])          # the chain's numbers are not under test
    monkeypatch.setattr(report, "compute_curves", lambda *a, **k: None)
    rc, _, err = run(capsys, "report", "--mesh", str(mesh_file), "--out", str(tmp_path / "rep"), "--walkers", "100",
                     "--thresholds-step", "5", "--no-progress")
    one_line_error(rc, err)
    assert "No space left on device" in err and "report.md" in err


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.EACCES])
def test_unwritable_policy_out_is_one_line_and_leaves_nothing(mesh_file, capsys, tmp_path, monkeypatch, code):
    import metastable.io.safeio as sio

    real_open = open

    def failing_open(path, mode="r", *a, **k):
        if "w" in mode and str(path).startswith(str(tmp_path)):
            raise OSError(code, os.strerror(code), str(path))
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(sio, "open", failing_open, raising=False)
    rc, out, err = run(capsys, "policy", "--mesh", str(mesh_file), "--kind", "1", "--out", str(tmp_path / "t.npz"))
    one_line_error(rc, err)
    assert os.strerror(code).split()[0] in err and out == "" and list(tmp_path.iterdir()) == []


def test_a_missing_parent_of_an_output_folder_is_announced(mesh_file, capsys, tmp_path, monkeypatch):
    import metastable.analysis.report as report

    def written(res, out, rows, meta):
        (out / "report.md").write_text("# report\n")
        return out

    monkeypatch.setattr(report, "write_report", written)
    monkeypatch.setattr(report, "table3", lambda *a, **k: [])
    monkeypatch.setattr(report, "compute_curves", lambda *a, **k: None)
    rc, _, err = run(capsys, "report", "--mesh", str(mesh_file), "--out", str(tmp_path / "new" / "deep" / "rep"))
    assert rc == 0 and f"creating {tmp_path / 'new'}" in err and (tmp_path / "new" / "deep" / "rep").is_dir()


def test_atomic_write_keeps_the_old_file_when_the_disk_is_full(tmp_path, monkeypatch):
    p = tmp_path / "summary.json"
    safeio.atomic_write_text(p, '{"old": 1}\n')

    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(safeio.os, "fsync", fsync)
    with pytest.raises(OSError) as e:
        safeio.atomic_write_text(p, '{"new": 2}\n')
    assert "disk full" in safeio.os_error_line(e.value, p)
    assert p.read_text() == '{"old": 1}\n' and sorted(x.name for x in tmp_path.iterdir()) == ["summary.json"]


def test_identify_out_is_checked_before_the_study_runs(capsys, tmp_path):
    t0 = time.monotonic()
    rc, _, err = run(capsys, "identify", "--out", str(tmp_path / "no" / "x.json"))
    one_line_error(rc, err)
    assert time.monotonic() - t0 < 5


# ----------------------------------------------------------------------------- defect 10: trivia

@pytest.mark.parametrize("state,msg", [
    ("1_0," + G1.split(",", 1)[1], "field 1 is '1_0'"),
    ("," + G1, "got 11 field(s)"),
    (G1.replace(",-0.0071,", ",,"), "field 3 is ''"),
])
def test_state_fields_are_read_strictly(capsys, state, msg):
    rc, _, err = run(capsys, "step", "--state", state, "--slope-deg", "0", "--controller", "1")
    one_line_error(rc, err)
    assert msg in err


def test_numbers_with_underscores_are_refused(capsys):
    rc, _, err = run(capsys, "step", "--state", G1, "--slope-deg", "1_0", "--controller", "1")
    assert rc == 2 and "1_0" in err and "Traceback" not in err


def test_a_device_is_not_reported_as_missing(capsys):
    rc, _, err = run(capsys, "mfpt", "--mesh", "/dev/zero", "--policy", "1")
    one_line_error(rc, err)
    assert "not a regular file" in err and "does not exist" not in err


def test_results_of_a_resumable_job_survive_a_torn_last_line(tmp_path):
    """append_jsonl / read_jsonl: what the resumable studies keep; an interrupted write loses one line only."""
    from metastable.io.safeio import append_jsonl, read_jsonl

    p = tmp_path / "rows.jsonl"
    assert read_jsonl(p) == []
    append_jsonl(p, {"key": "a", "v": 1.5})
    append_jsonl(p, {"key": "b", "v": None})
    with open(p, "a") as fh:
        fh.write('{"key": "c", "v"')          # killed mid-line
    assert read_jsonl(p) == [{"key": "a", "v": 1.5}, {"key": "b", "v": None}]
