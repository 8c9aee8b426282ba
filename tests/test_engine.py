"""Step engines: the Ray engine gives bit for bit the local engine's meshes and walks, survives a
killed worker, resumes a local checkpoint, and a bad --ray-address fails in seconds.

Every Ray instance here is fresh and on 127.0.0.1 (conftest sets RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0).
"""

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

from metastable import cli
from metastable.engine import EngineError, LocalEngine, RayEngine, make_engine, validate_ray_address
from metastable.analysis.mesh import build_mesh
from metastable.analysis.montecarlo import walk_monte_carlo

R = np.array([0.05, 0.1, 0.02, 0.05, 0.05, 0.5, 0.8, 0.3, 0.5, 0.4])
D_MAX = 100.0          # a few states: three waves of real step simulations


def assert_same_mesh(a, b):
    for f in ("states", "weights_r", "T_d", "reasons", "durations"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)   # bitwise
    assert a.d_max == b.d_max


def assert_same_walks(a, b):
    np.testing.assert_array_equal(a.steps, b.steps)
    np.testing.assert_array_equal(a.censored, b.censored)
    assert a.reasons == b.reasons and a.controller_usage == b.controller_usage


@pytest.fixture(scope="module")
def P(gait1, gait2):
    return np.array([gait1.state, gait2.state])


@pytest.fixture(scope="module")
def local_mesh(P):
    return build_mesh(P, R, D_MAX, progress=False, batch_states=1)


@pytest.fixture(scope="module")
def two_node_cluster():
    """A simulated two-node Ray cluster (one CPU each) on loopback."""
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    yield c
    c.shutdown()


@pytest.fixture
def cluster_engine(two_node_cluster):
    eng = RayEngine(two_node_cluster.address, min_chunk_rows=4)
    yield eng
    eng.close()


@pytest.mark.slow
def test_ray_mesh_walks_and_resume_equal_local_on_two_nodes(P, local_mesh, cluster_engine, tmp_path):
    eng = cluster_engine
    assert eng.workers == 2
    assert len({w["node_id"] for w in eng.worker_info()}) == 2          # one worker per node
    import ray

    assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}   # loopback only
    ray_mesh = build_mesh(P, R, D_MAX, progress=False, batch_states=1, step_fn=eng)
    assert local_mesh.n_states >= 3 and 0 < (local_mesh.T_d == local_mesh.n_states).mean() < 1
    assert_same_mesh(ray_mesh, local_mesh)
    assert ray_mesh.metadata["step_simulations"] == local_mesh.metadata["step_simulations"]
    # a checkpoint written on the local engine resumes on Ray to the same mesh
    ck = tmp_path / "ck.npz"
    assert build_mesh(P, R, D_MAX, progress=False, batch_states=1, checkpoint=ck, checkpoint_every_s=1e9,
                      stop_after_batches=2) is None
    assert_same_mesh(build_mesh(P, R, D_MAX, progress=False, batch_states=1, checkpoint=ck, step_fn=eng),
                     local_mesh)
    # Monte Carlo walks: same steps to failure, reasons and controller usage
    args = ("random", 0.0, 2.0, 6, 7, 25)
    assert_same_walks(walk_monte_carlo(*args, start_state=P[0], step_fn=eng),
                      walk_monte_carlo(*args, start_state=P[0]))
    assert eng.tasks > eng.batches            # batches really were cut into chunks


@pytest.mark.slow
def test_more_workers_than_cpus_is_a_clear_error(two_node_cluster):
    with pytest.raises(EngineError, match="has 2 CPUs; cannot run 3 workers"):
        RayEngine(two_node_cluster.address, workers=3)


@pytest.mark.slow
def test_ray_worker_killed_mid_mesh_is_retried(P, local_mesh, cluster_engine):
    eng = cluster_engine
    victim = eng.worker_info()[0]["pid"]
    calls = []

    def step_fn(X, S, C, cfg):
        calls.append(len(X))
        timer = None
        if len(calls) == 2:          # SIGKILL a worker while it simulates the second batch
            timer = threading.Timer(0.05, os.kill, (victim, signal.SIGKILL))
            timer.start()
        try:
            return eng(X, S, C, cfg)
        finally:
            if timer is not None:
                timer.join()

    step_fn.workers = eng.workers
    m = build_mesh(P, R, D_MAX, progress=False, batch_states=1, step_fn=step_fn)
    assert_same_mesh(m, local_mesh)
    assert len(calls) > 2
    pids = {w["pid"] for w in eng.worker_info()}
    assert victim not in pids and len(pids) == 2       # the dead worker was replaced


def test_local_engine_is_step_batch(P):
    from metastable.dynamics.step import step_batch

    eng = make_engine("local")
    assert isinstance(eng, LocalEngine) and eng.workers >= 1
    X = np.repeat(P, 3, axis=0)
    S = np.deg2rad([-1.0, 0.0, 1.0] * 2)
    C = [1, 2, 1, 2, 1, 2]
    for a, b in zip(eng(X, S, C), step_batch(X, S, C)):
        np.testing.assert_array_equal(a, b)


def test_ray_address_validation():
    assert validate_ray_address("auto") == "auto"
    assert validate_ray_address("10.1.2.3:6379") == "10.1.2.3:6379"
    assert validate_ray_address("head-node.cluster:6379") == "head-node.cluster:6379"
    for bad in ("nonsense", "host:", "host:0", "host:70000", ":6379", "ray://x:10001", ""):
        with pytest.raises(ValueError, match="HOST:PORT"):
            validate_ray_address(bad)
    with pytest.raises(ValueError, match="needs --engine ray"):
        make_engine("local", address="auto")
    with pytest.raises(ValueError):
        make_engine("dask")


def _closed_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


WALK = ["walk", "--controller", "1", "--mean-deg", "0", "--sigma-deg", "1", "--runs", "2", "--no-progress"]


def run_cli(capsys, *argv):
    t0 = time.monotonic()
    rc = cli.main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err, time.monotonic() - t0


@pytest.mark.parametrize("extra, message", [
    (["--engine", "ray", "--ray-address", "nonsense"], "must be 'auto' or HOST:PORT"),
    (["--engine", "ray", "--ray-address", "127.0.0.1:{closed}"], "no Ray cluster at 127.0.0.1:"),
    (["--ray-address", "127.0.0.1:6379"], "need --engine ray"),
    (["--engine", "ray", "--ray-workers", "0"], "--ray-workers must be >= 1"),
])
def test_bad_ray_address_is_a_one_line_error_in_seconds(capsys, extra, message):
    extra = [e.format(closed=_closed_port()) for e in extra]
    rc, out, err, dt = run_cli(capsys, *WALK, *extra)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metastable walk: error:") and message in lines[0], err
    assert dt < 10.0


def test_address_that_is_not_ray_times_out_in_seconds(capsys, tmp_path):
    """Something listens at the address but does not speak Ray: ray.init would wait for minutes."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        port = srv.getsockname()[1]
        rc, out, err, dt = run_cli(capsys, "mesh", "--d-max", "1", "--out", str(tmp_path / "m"), "--engine", "ray",
                                   "--ray-address", f"127.0.0.1:{port}", "--ray-timeout", "4")
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "127.0.0.1:" in lines[0] and lines[0].startswith("metastable mesh: error:"), err
    assert dt < 20.0
    assert not (tmp_path / "m").exists()         # failed before any work
    with pytest.raises(EngineError):
        RayEngine(f"127.0.0.1:{_closed_port()}")


@pytest.mark.slow
def test_walk_command_on_a_local_ray_instance_equals_local(capsys, P):
    """--engine ray without an address: a fresh local instance (loopback) with this machine's cores."""
    import json

    import ray

    argv = ["walk", "--controller", "2", "--mean-deg", "1", "--sigma-deg", "1.5", "--runs", "5", "--seed", "3",
            "--max-steps", "30", "--no-progress"]
    rc, out_local, _, _ = run_cli(capsys, *argv)
    assert rc == 0
    rc, out_ray, err, _ = run_cli(capsys, *argv, "--engine", "ray")
    assert rc == 0, err
    assert json.loads(out_ray) == json.loads(out_local)
    assert "ray engine: " in err and "local instance" in err
    assert not ray.is_initialized()             # the command shut its instance down
