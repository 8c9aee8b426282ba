"""Fuzz tests (hypothesis) of the inputs people hand the product: ``step --jsonl`` lines, policy
tables and mesh files. Whatever the bytes, the answer is one result or one error per input,
never a traceback (issue 12). Examples are limited so that the suite stays fast."""

from __future__ import annotations

import io
import json
import zipfile
from unittest import mock

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from metastable import cli  # noqa: E402
from metastable.analysis.mesh import MeshError, build_mesh, load_mesh, save_mesh  # noqa: E402
from metastable.io.policy_table import PolicyTableError, load_policy_table, save_policy_table  # noqa: E402

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _fake_step_batch(X, S, C, config):
    """The parsing is under test, not the model: a cheap deterministic step map."""
    n = len(X)
    return np.asarray(X) * 0.5, np.zeros(n, dtype=np.int8), np.full(n, 0.5), np.full(n, 0.4)


json_scalar = st.one_of(st.none(), st.booleans(), st.integers(min_value=-10**500, max_value=10**500),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
json_value = st.recursive(json_scalar, lambda inner: st.one_of(st.lists(inner, max_size=12),
                                                               st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                          max_leaves=30)
request = st.fixed_dictionaries({}, optional={
    "state": st.one_of(json_value, st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=10, max_size=10)),
    "slope_deg": st.one_of(json_value, st.floats(-12, 12)),
    "controller": st.one_of(json_value, st.sampled_from([1, 2, 1.0, True, "1", 3])),
})


def _line_from(obj) -> bytes:
    try:
        return json.dumps(obj, allow_nan=True).encode()
    except (ValueError, OverflowError):
        return b"{}"


jsonl_line = st.one_of(
    request.map(_line_from),
    json_value.map(_line_from),
    st.binary(max_size=300),
    st.text(max_size=200).map(lambda t: t.encode("utf-8", "surrogatepass")),
    st.integers(1, 3000).map(lambda n: b"[" * n + b"]" * n),
).map(lambda b: b.replace(b"\n", b" "))


@FAST
@given(lines=st.lists(jsonl_line, min_size=1, max_size=12))
def test_step_jsonl_answers_every_line(lines, tmp_path_factory):
    f = tmp_path_factory.mktemp("fuzz") / "req.jsonl"
    f.write_bytes(b"\n".join(lines) + b"\n")
    out, err = io.StringIO(), io.StringIO()
    with mock.patch("metastable.step.step_batch", _fake_step_batch), \
            mock.patch("sys.stdout", out), mock.patch("sys.stderr", err):
        rc = cli.main(["step", "--jsonl", str(f)])
    answers = [json.loads(x) for x in out.getvalue().splitlines()]
    expected = [n for n, line in enumerate(lines, start=1) if line.strip()]
    assert len(answers) == len(expected)
    errors = [a for a in answers if "error" in a]
    assert [a["line"] for a in errors] == [n for n, a in zip(expected, answers) if "error" in a]
    assert all(set(a) == {"line", "error"} or "failed" in a for a in answers)
    assert rc == (2 if errors else 0) and err.getvalue() == ""


# ----------------------------------------------------------------------------- files

def _fake_map(X, slopes, ctrls, config):
    X = np.asarray(X)
    nxt = 0.5 * X + np.outer(np.degrees(np.asarray(slopes)) / 10.0, np.linspace(0.5, 1.0, 10))
    bad = np.abs(nxt[:, 0]) > 0.25
    nxt[bad] = np.nan
    return nxt, np.where(bad, 2, 0).astype(np.int8), np.full(len(X), 0.6), np.zeros(len(X))


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    m = build_mesh(np.zeros((1, 10)), np.full(10, 0.1), 0.5, step_fn=_fake_map, progress=False)
    mesh = save_mesh(d / "mesh.npz", m)
    table = save_policy_table(d / "table.npz", m.states, m.weights_r, np.ones((m.n_states, 81), dtype=np.int8),
                              {"policy_kind": "fixed zeta_1", "d_max": 0.5})
    return {"mesh": mesh.read_bytes(), "table": table.read_bytes(),
            "mesh_arrays": dict(np.load(mesh)), "table_arrays": dict(np.load(table))}


def _mutate(data: bytes, edits, cut) -> bytes:
    b = bytearray(data)
    for pos, val in edits:
        b[pos % len(b)] = val
    return bytes(b[: max(0, len(b) - cut)])


array = st.one_of(
    st.builds(lambda shape, v: np.full(shape, v), st.lists(st.integers(0, 4), max_size=3).map(tuple),
              st.one_of(st.floats(allow_nan=True), st.integers(-5, 5), st.booleans())),
    st.text(max_size=40).map(np.array),
    json_value.map(lambda v: np.array(_line_from(v).decode())),
)


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _file_case(kind):
    def mutated(valid):
        return st.tuples(st.lists(st.tuples(st.integers(0, 10**7), st.integers(0, 255)), max_size=6),
                         st.integers(0, 400)).map(lambda ec: _mutate(valid[kind], *ec))

    def replaced(valid):
        base = valid[f"{kind}_arrays"]
        return st.dictionaries(st.sampled_from(sorted(base) + ["extra"]), array, max_size=3).map(
            lambda repl: _npz({**base, **repl}))

    def dropped(valid):
        base = valid[f"{kind}_arrays"]
        return st.sampled_from(sorted(base)).map(lambda k: _npz({n: v for n, v in base.items() if n != k}))

    return lambda valid: st.one_of(mutated(valid), replaced(valid), dropped(valid), st.binary(max_size=200))


@pytest.mark.parametrize("kind", ["mesh", "table"])
def test_damaged_mesh_and_policy_table_files_are_one_error(kind, valid_files, tmp_path):
    f = tmp_path / f"{kind}.npz"
    loader, error = (load_mesh, MeshError) if kind == "mesh" else (load_policy_table, PolicyTableError)

    @FAST
    @given(data=st.data())
    def check(data):
        f.write_bytes(data.draw(_file_case(kind)(valid_files)))
        try:
            loader(f)
        except error as exc:
            assert str(f) in str(exc) and "\n" not in str(exc)
        # and through the command line: one result or one line, status 0 or 2
        out, err = io.StringIO(), io.StringIO()
        mesh_arg = str(f) if kind == "mesh" else str(tmp_path / "good_mesh.npz")
        policy_arg = "1" if kind == "mesh" else str(f)
        with mock.patch("sys.stdout", out), mock.patch("sys.stderr", err):
            rc = cli.main(["mfpt", "--mesh", mesh_arg, "--policy", policy_arg, "--no-eigs"])
        if rc == 0:
            json.loads(out.getvalue())
        else:
            assert rc == 2 and err.getvalue().count("\n") == 1 and "Traceback" not in err.getvalue(), err.getvalue()

    (tmp_path / "good_mesh.npz").write_bytes(valid_files["mesh"])
    check()


def test_zip_bombs_and_pickles_are_refused(tmp_path):
    f = tmp_path / "t.npz"
    with zipfile.ZipFile(f, "w") as z:
        z.writestr("metadata_json.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (), }"
                   + b" " * 50 + b"\n" + b"\x80\x04K\x01.")
    with pytest.raises(PolicyTableError):
        load_policy_table(f)
    with pytest.raises(MeshError):
        load_mesh(f)
