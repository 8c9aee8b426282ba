"""Issue 12 (reliability) for metastable-walk without starting ROS: arguments refused before any
process starts, and the summary of a recording written atomically, with a full disk in one line."""

from __future__ import annotations

import errno
import json
import math
import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("rosbags")
runner = pytest.importorskip("metastable_launch.runner")
from test_reliability_recording import _write_choices  # noqa: E402


def _walk(tmp_path, *args):
    from metastable_launch import dds
    env = dds.dds_env(int(os.environ.get("ROS_DOMAIN_ID", "21")), tmp_path / "roslog")
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "metastable_launch.runner", *args], env=env, capture_output=True,
                         text=True, timeout=120)
    return res, time.monotonic() - t0


@pytest.mark.parametrize("args,msg", [
    (["--gait-slope-deg", "45"], "--gait-slope-deg must be within [-10, 10]"),
    (["--mean-deg", "nan"], "must be a finite number"),
    (["--sigma-deg", "-1"], "--sigma-deg must be within [0, 10]"),
    (["--steps", "x"], "invalid"),
])
def test_bad_arguments_are_refused_before_any_process_starts(tmp_path, args, msg):
    res, dt = _walk(tmp_path, "--out", str(tmp_path / "run"), *args)
    assert res.returncode == 2 and msg in res.stderr, res.stderr
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "run" / "pids.json").exists()  # no node was started


def test_out_that_is_a_file_is_one_line(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    res, _ = _walk(tmp_path, "--out", str(f / "run"))
    assert res.returncode == 2 and "is not a folder" in res.stderr and res.stderr.count("\n") == 1


class _A:
    json = False
    quiet = True


def test_summary_of_a_run_with_a_nan_choice(tmp_path, capsys):
    """Defect 1 at the runner: a NaN on policy/choice ended the run in a traceback, no summary.json."""
    out = tmp_path / "run"
    out.mkdir()
    _write_choices(out / "bag", [1.0, 2.0, math.nan, 1.0])
    rc = runner._report(_A(), out, out / "bag", 0, {"sig": None}, 1.0, {})
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["decisions"] == 3 and s["invalid_values"] == {"/policy/choice": 1}


def test_full_disk_while_writing_the_summary_keeps_the_recording(tmp_path, capsys, monkeypatch):
    """Defect 6 at the runner: with the disk full it crashed and left summary.json empty."""
    import metastable.io.safeio as safeio

    out = tmp_path / "run"
    out.mkdir()
    _write_choices(out / "bag", [1.0, 2.0])
    (out / "summary.json").write_text('{"previous": true}\n')
    bag_bytes = {p.name: p.read_bytes() for p in (out / "bag").iterdir()}

    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(safeio.os, "fsync", fsync)
    rc = runner._report(_A(), out, out / "bag", 0, {"sig": None}, 1.0, {})
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "disk full" in err and "is kept" in err
    assert (out / "summary.json").read_text() == '{"previous": true}\n'  # never empty or half written
    assert {p.name: p.read_bytes() for p in (out / "bag").iterdir()} == bag_bytes
    assert sorted(p.name for p in out.iterdir()) == ["bag", "summary.json"]  # no temporary file left
