"""Step engines: where the batches of step simulations of meshing and Monte Carlo walks run.

An engine is a callable with the signature and results of :func:`metastable.step.step_batch`,

    engine(states (K, 10), slopes_rad (K,), controllers (K,), config) -> (next_states, fail_codes,
                                                                         durations_s, step_lengths_m),

so :func:`metastable.mesh.build_mesh` (``step_fn=``) and
:func:`metastable.montecarlo.walk_monte_carlo` (``step_fn=``) take either one.

* :class:`LocalEngine` -- ``step_batch`` on this machine's cores (numba threads).
* :class:`RayEngine` -- every batch is cut into chunks of rows that run on a pool of Ray actors,
  one per CPU of the cluster, each with one numba thread and its kernels compiled (loaded from
  numba's cache) and warmed up when it starts; the chunks come back in order and are reassembled
  on the driver. The Algorithm-1 bookkeeping and the walkers' random streams stay on the driver.

Same results. The step kernel integrates every row on its own (no state shared between rows), so a
row's result depends only on that row and the model: the Ray engine returns bit for bit what the
local engine returns for the same inputs, however the batch is cut, as long as every node runs the
same compiled code (same package versions and CPU type; ``docs/cluster.md``). A worker that dies is
restarted by Ray and its chunk is run again (``max_task_retries``); if Ray gives up on it, the
driver sends the chunk to another worker, so the result is the same either way.

Loopback. A local Ray instance started here binds to 127.0.0.1 only
(``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` and ``_node_ip_address``) and sends no usage statistics
(``RAY_USAGE_STATS_ENABLED=0``); SPEC.md section 10.
"""

from __future__ import annotations

import importlib.util
import math
import os
import re
import socket
import subprocess
import sys
import time

import numpy as np

from metastable.config import DEFAULT_CONFIG, ModelConfig

ENGINES = ("local", "ray")
DEFAULT_CONNECT_TIMEOUT_S = 20.0

__all__ = ["ENGINES", "EngineError", "LocalEngine", "RayEngine", "make_engine", "add_engine_arguments",
           "engine_from_args"]


class EngineError(RuntimeError):
    """An engine could not be started or reached (bad address, no cluster, missing package)."""


class LocalEngine:
    """:func:`metastable.step.step_batch` on this machine (all numba threads)."""

    name = "local"

    def __call__(self, states, slopes_rad, controllers, config: ModelConfig = DEFAULT_CONFIG):
        from metastable.dynamics.step import step_batch

        return step_batch(states, slopes_rad, controllers, config)

    @property
    def workers(self) -> int:
        """Number of numba threads the local engine steps with."""
        import numba

        return int(numba.get_num_threads())

    def describe(self) -> dict:
        """``{"engine": "local", "workers": N}`` for logs and result metadata."""
        return {"engine": "local", "workers": self.workers}

    def close(self) -> None:
        """Nothing to release: the local engine owns no processes."""
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------- Ray

class _StepWorker:
    """Body of a Ray actor: one numba thread, kernels warm; runs chunks of a batch."""

    def __init__(self):
        import numba

        numba.set_num_threads(1)
        from metastable.dynamics.step import step_batch

        # compile (or load from numba's cache) and run the kernel once: the first real chunk
        # then costs only its own simulations
        x = np.zeros((1, 10))
        step_batch(x, np.zeros(1), np.ones(1, np.int64))
        self._step = step_batch

    def run(self, X, S, C, config):
        """One chunk of steps: :func:`metastable.step.step_batch` on this worker's warm kernels."""
        return self._step(X, S, C, config)

    def info(self):
        """``{"pid", "node_id"}`` of this worker process."""
        import ray

        return {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}


_HOSTPORT = re.compile(r"^(?P<host>\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.\-]+):(?P<port>[0-9]{1,5})$")


def validate_ray_address(address: str) -> str:
    """``auto`` or ``HOST:PORT`` (the GCS address printed by ``ray start --head``); ValueError otherwise."""
    a = str(address).strip()
    if a == "auto":
        return a
    m = _HOSTPORT.match(a)
    if not m or not (1 <= int(m.group("port")) <= 65535):
        raise ValueError(f"--ray-address must be 'auto' or HOST:PORT (e.g. 10.0.0.5:6379), got {address!r}")
    return a


def _probe_ray_address(address: str, timeout_s: float) -> None:
    """Fail fast, with a one-line EngineError, if no Ray cluster answers at ``address``.

    ``ray.init`` waits for an unreachable or non-Ray address far longer than a minute, so first a
    TCP connection to HOST:PORT (refused at once if nothing listens), then a full connection from a
    child process that is killed after ``timeout_s``.
    """
    if address != "auto":
        host, port = address.rsplit(":", 1)
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=min(5.0, timeout_s)):
                pass
        except OSError as exc:
            raise EngineError(f"no Ray cluster at {address}: {exc.strerror or exc} (start one with "
                              "'ray start --head' and pass the address it prints)") from None
    code = ("import ray,sys\n"
            f"ray.init(address={address!r}, include_dashboard=False, logging_level='ERROR', log_to_driver=False)\n"
            "print(int(ray.cluster_resources().get('CPU', 0)))\n")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s,
                           env=_ray_env(dict(os.environ)))
    except subprocess.TimeoutExpired:
        raise EngineError(f"no Ray cluster answered at {address} within {timeout_s:g} s") from None
    if r.returncode != 0:
        lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit status {r.returncode}"
        if "Could not find any running Ray instance" in r.stderr:
            last = "no running Ray instance found (start one with 'ray start --head', or give HOST:PORT)"
        raise EngineError(f"cannot connect to Ray at {address}: {last}")


def _ray_env(env: dict) -> dict:
    env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    return env


class RayEngine:
    """Batches of step simulations on a pool of Ray actors (module docstring).

    Parameters
    ----------
    address : str, optional
        ``None``: start a local Ray instance with this machine's cores (on 127.0.0.1 only).
        ``"auto"``: the cluster this machine belongs to (``ray start``); ``"HOST:PORT"``: the head
        node's GCS address. If Ray is already initialised in this process, that instance is used.
    workers : int, optional
        Actors in the pool (default: the cluster's CPUs); each uses one CPU.
    chunks_per_worker : int
        A batch is cut into about ``workers * chunks_per_worker`` chunks (load balance).
    min_chunk_rows : int
        Smallest chunk, so that Ray's per-task overhead (~1 ms) stays small against the
        simulations (~1 ms each).
    connect_timeout_s : float
        How long to wait for a cluster at ``address`` (EngineError after that).
    max_task_retries : int
        Times Ray restarts a dead actor and reruns its chunk before the driver takes over.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, *, chunks_per_worker: int = 3,
                 min_chunk_rows: int = 8, connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
                 max_task_retries: int = 3):
        if importlib.util.find_spec("ray") is None:  # an optional dependency: say what to install
            raise EngineError("the ray engine needs the 'ray' package (pip install -r requirements.txt)")
        import ray

        if workers is not None and (int(workers) != workers or workers < 1):
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        if chunks_per_worker < 1 or min_chunk_rows < 1:
            raise ValueError("chunks_per_worker and min_chunk_rows must be >= 1")
        self._ray = ray
        self._owns = False
        self.address = address
        if not ray.is_initialized():
            _ray_env(os.environ)
            if address is None:
                # a fresh local instance (never a cluster left behind in Ray's temp folder), loopback only
                os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
                ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                         logging_level="WARNING", _node_ip_address="127.0.0.1")
            else:
                address = validate_ray_address(address)
                _probe_ray_address(address, connect_timeout_s)
                ray.init(address=address, include_dashboard=False, logging_level="WARNING")
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 0))
        n = int(workers) if workers is not None else cpus
        self._actors = []
        if n < 1 or n > cpus:
            self.close()
            raise EngineError(f"the Ray cluster has {cpus} CPUs; cannot run {n} workers of one CPU each")
        self._max_task_retries = int(max_task_retries)
        self._actor_cls = ray.remote(num_cpus=1, max_restarts=self._max_task_retries,
                                     max_task_retries=self._max_task_retries)(_StepWorker)
        self._actors = [self._actor_cls.remote() for _ in range(n)]
        start_timeout = max(60.0, 3 * connect_timeout_s)
        try:
            ray.get([a.info.remote() for a in self._actors], timeout=start_timeout)   # every worker up and warm
        except Exception as exc:  # noqa: BLE001 - any failure to start is reported as one line
            self.close()
            if isinstance(exc, ray.exceptions.GetTimeoutError):
                raise EngineError(f"{n} Ray workers did not start within {start_timeout:g} s (are the cluster's "
                                  "CPUs busy with other jobs?)") from None
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise EngineError(f"Ray workers could not start (is metastable installed on every node?): {first}") from None
        self.chunks_per_worker = int(chunks_per_worker)
        self.min_chunk_rows = int(min_chunk_rows)
        self.batches = 0
        self.tasks = 0
        self.retried_chunks = 0

    @property
    def workers(self) -> int:
        """Number of Ray actors (each one a warm step kernel)."""
        return len(self._actors)

    def describe(self) -> dict:
        """``{"engine": "ray", "workers": N, "address": ...}`` for logs and result metadata."""
        return {"engine": "ray", "workers": self.workers, "address": self.address or "local instance"}

    def worker_info(self) -> list:
        """``{"pid", "node_id"}`` of every worker (tests use it to kill one)."""
        return self._ray.get([a.info.remote() for a in self._actors])

    def __call__(self, states, slopes_rad, controllers, config: ModelConfig = DEFAULT_CONFIG):
        ray = self._ray
        from metastable.dynamics.step import validate_batch

        X, S, C = validate_batch(states, slopes_rad, controllers)
        K = X.shape[0]
        nxt = np.empty((K, 10))
        codes = np.empty(K, dtype=np.int8)
        dur = np.empty(K)
        lengths = np.empty(K)
        self.batches += 1
        if K == 0:
            return nxt, codes, dur, lengths
        size = max(self.min_chunk_rows, -(-K // (self.workers * self.chunks_per_worker)))
        bounds = [(lo, min(K, lo + size)) for lo in range(0, K, size)]
        cfg = ray.put(config)
        pending = list(range(len(bounds)))[::-1]
        inflight: dict = {}
        # two chunks in flight per worker, so that a worker never waits for the driver
        slots = [w for _ in range(2) for w in range(self.workers)][::-1]
        failures = 0

        def submit(w):
            c = pending.pop()
            lo, hi = bounds[c]
            actor = self._actors[w]
            inflight[actor.run.remote(X[lo:hi], S[lo:hi], C[lo:hi], cfg)] = (c, w, actor)
            self.tasks += 1

        while pending or inflight:
            while pending and slots:
                submit(slots.pop())
            ready, _ = ray.wait(list(inflight), num_returns=1)
            ref = ready[0]
            c, w, actor = inflight.pop(ref)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:   # the step itself raised: not a worker death
                raise exc.as_instanceof_cause() from None
            except (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError) as exc:
                # Ray restarted the worker and reran the chunk max_task_retries times already
                failures += 1
                self.retried_chunks += 1
                if failures > 4 * self.workers + self._max_task_retries:
                    raise EngineError(f"Ray workers keep dying ({failures} chunks lost); last: {exc}") from None
                if self._actors[w] is actor:                 # replace it once, not once per lost chunk
                    self._actors[w] = self._actor_cls.remote()
                pending.append(c)
                slots.append(w)
                continue
            lo, hi = bounds[c]
            nxt[lo:hi], codes[lo:hi], dur[lo:hi], lengths[lo:hi] = out
            slots.append(w)
        return nxt, codes, dur, lengths

    def close(self) -> None:
        """Stop the workers; shut Ray down if this engine started or connected it."""
        ray = self._ray
        for a in getattr(self, "_actors", []):
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self._actors = []
        if self._owns and ray.is_initialized():
            ray.shutdown()
        self._owns = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_engine(kind: str = "local", address: str | None = None, workers: int | None = None, **kwargs):
    """An engine by name: ``"local"`` (``address`` must be None) or ``"ray"`` (:class:`RayEngine`)."""
    if kind not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {kind!r}")
    if kind == "local":
        if address is not None:
            raise ValueError("--ray-address needs --engine ray")
        return LocalEngine()
    return RayEngine(address, workers, **kwargs)


# ----------------------------------------------------------------------------- command line

def add_engine_arguments(p) -> None:
    """``--engine``, ``--ray-address``, ``--ray-workers``, ``--ray-timeout`` on an argparse parser."""
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="where the step simulations run: this machine (local) or a Ray cluster (ray)")
    p.add_argument("--ray-address", metavar="auto|HOST:PORT",
                   help="Ray cluster to join ('auto': the one this machine belongs to); default with "
                        "--engine ray: a local Ray instance with this machine's cores")
    p.add_argument("--ray-workers", type=int, metavar="N", help="Ray workers (default: the cluster's CPUs)")
    p.add_argument("--ray-timeout", type=float, default=DEFAULT_CONNECT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for the Ray cluster at --ray-address")


def engine_from_args(a):
    """The engine selected on the command line; ValueError/EngineError carry one-line messages."""
    if a.engine == "local" and (a.ray_address is not None or a.ray_workers is not None):
        raise ValueError("--ray-address and --ray-workers need --engine ray")
    if a.ray_workers is not None and a.ray_workers < 1:
        raise ValueError(f"--ray-workers must be >= 1, got {a.ray_workers}")
    if not (a.ray_timeout > 0 and math.isfinite(a.ray_timeout)):
        raise ValueError(f"--ray-timeout must be a positive number of seconds, got {a.ray_timeout}")
    if a.engine == "ray" and a.ray_address is not None:
        validate_ray_address(a.ray_address)
    t0 = time.time()
    eng = make_engine(a.engine, a.ray_address, a.ray_workers,
                      **({"connect_timeout_s": a.ray_timeout} if a.engine == "ray" else {}))
    if a.engine == "ray":
        print(f"ray engine: {eng.workers} workers ({eng.describe()['address']}), ready in {time.time() - t0:.1f} s",
              file=sys.stderr, flush=True)
    return eng
