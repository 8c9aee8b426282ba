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
DDS hygiene for every process of the stack: host-only discovery, own domain, own log folder.

SPEC.md section 9: default discovery multicasts out of the network interface, so every process
that touches ROS gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` *and*
``FASTDDS_BUILTIN_TRANSPORTS=SHM``, either of which keeps DDS on this host. With both, the
localhost range is in effect: discovery over UDP on the loopback, the data through shared
memory; docs/ros.md "DDS hygiene" has what was measured. Each process also gets its own
``ROS_DOMAIN_ID`` (0..101; 233 makes rclpy exit silently) and a writable ``ROS_LOG_DIR``.
Fast DDS leaves files in /dev/shm when a participant is killed; :class:`ShmJanitor` removes
exactly the files that appeared while it was watching and that no live process holds open.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

DOMAIN_MIN, DOMAIN_MAX = 0, 101
SAFE_ENV = {
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    "FASTDDS_BUILTIN_TRANSPORTS": "SHM",
}
# Variables that could widen discovery again (static peers, XML profiles, the old switch).
_UNSAFE = (
    "ROS_STATIC_PEERS",
    "FASTRTPS_DEFAULT_PROFILES_FILE",
    "FASTDDS_DEFAULT_PROFILES_FILE",
    "ROS_DISCOVERY_SERVER",
    "ROS_LOCALHOST_ONLY",
)
SHM_DIR = Path("/dev/shm")


def domain_id_for(pid: int | None = None, offset: int = 0) -> int:
    """Return a domain id in [1, 100] derived from a pid (so parallel runs rarely share one)."""
    pid = os.getpid() if pid is None else int(pid)
    return 1 + (pid + offset) % 100


def validate_domain_id(domain_id) -> int:
    d = int(domain_id)
    if not DOMAIN_MIN <= d <= DOMAIN_MAX:
        raise ValueError(f"ROS_DOMAIN_ID must be in [{DOMAIN_MIN}, {DOMAIN_MAX}], got {d}")
    return d


def dds_env(
    domain_id: int | None = None,
    log_dir: str | os.PathLike | None = None,
    base: dict | None = None,
) -> dict:
    """Return the environment of a child process that touches ROS (a copy of ``base``)."""
    env = dict(os.environ if base is None else base)
    for k in _UNSAFE:
        env.pop(k, None)
    env.update(SAFE_ENV)
    env["ROS_DOMAIN_ID"] = str(
        validate_domain_id(domain_id_for() if domain_id is None else domain_id)
    )
    if log_dir is None:
        log_dir = tempfile.mkdtemp(prefix="metastable-roslog-")
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    env["ROS_LOG_DIR"] = str(log_dir)
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env


def apply_dds_env(domain_id: int | None = None, log_dir=None) -> dict:
    """Set the safe DDS variables in this process (before ``rclpy.init``); returns them."""
    env = dds_env(domain_id, log_dir)
    for k in _UNSAFE:
        os.environ.pop(k, None)
    for k in (*SAFE_ENV, "ROS_DOMAIN_ID", "ROS_LOG_DIR", "RCUTILS_COLORIZED_OUTPUT"):
        os.environ[k] = env[k]
    return {k: env[k] for k in (*SAFE_ENV, "ROS_DOMAIN_ID", "ROS_LOG_DIR")}


def check_env(env: dict | None = None) -> None:
    """Raise RuntimeError unless ``env`` (default os.environ) keeps DDS on this host."""
    env = os.environ if env is None else env
    for k, v in SAFE_ENV.items():
        if env.get(k) != v:
            raise RuntimeError(
                f"refusing to touch ROS: {k} must be {v!r} (SPEC.md section 9), got {env.get(k)!r}"
            )
    if "ROS_DOMAIN_ID" not in env:
        raise RuntimeError("refusing to touch ROS: ROS_DOMAIN_ID is not set")
    validate_domain_id(env["ROS_DOMAIN_ID"])
    if not env.get("ROS_LOG_DIR"):
        raise RuntimeError("refusing to touch ROS: ROS_LOG_DIR is not set")


def _open_shm_files(ignore_pids=(), shm_dir: Path = SHM_DIR) -> set[str]:
    """Names of files in ``shm_dir`` some process holds open or mapped (via /proc/*/fd, maps)."""
    held = set()
    ignore = {str(p) for p in ignore_pids}
    prefix = str(Path(shm_dir).resolve()).rstrip("/") + "/"
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or proc.name in ignore:
            continue
        try:
            for fd in (proc / "fd").iterdir():
                try:
                    t = os.readlink(fd)
                except OSError:
                    continue
                if t.startswith(prefix):
                    held.add(t[len(prefix):].split(" ")[0])
            with open(proc / "maps") as f:
                for line in f:
                    i = line.find(prefix)
                    if i >= 0:
                        held.add(line[i + len(prefix):].strip().split(" ")[0])
        except OSError:
            continue
    return held


class ShmJanitor:
    """
    Remember /dev/shm at start; :meth:`clean` removes files created since that nobody holds open.

    Only files that appeared after the snapshot are candidates, so other people's segments are
    never touched; of those, files still mapped or open by a live process (a parallel run) stay.
    """

    def __init__(self, shm_dir: Path = SHM_DIR):
        self.dir = Path(shm_dir)
        self.before = self._listing()

    def _listing(self) -> set[str]:
        try:
            return {p.name for p in self.dir.iterdir()}
        except OSError:
            return set()

    def new_files(self) -> set[str]:
        return self._listing() - self.before

    def clean(self, exiting: bool = False) -> list[str]:
        """
        Remove new, unheld Fast DDS files.

        ``exiting=True``: this process is about to exit (its participants are destroyed), so files
        only it still maps (Fast DDS caches the segments of peers it talked to) count as unheld.
        """
        new = self.new_files()
        if not new:
            return []
        held = _open_shm_files(ignore_pids=(os.getpid(),) if exiting else (), shm_dir=self.dir)
        removed = []
        for name in sorted(new - held):
            if not (
                name.startswith("fastrtps_")
                or name.startswith("fast_datasharing")
                or name.startswith("sem.fastrtps_")
                or name.startswith("fastdds")
            ):
                continue
            try:
                (self.dir / name).unlink()
                removed.append(name)
            except OSError:
                pass
        return removed


_FASTDDS_PREFIXES = ("fastrtps_", "fastdds_", "fast_datasharing", "sem.fastrtps_", "sem.fastdds_")


def _shm_group(name: str) -> str:
    """
    Return the segment a Fast DDS /dev/shm file belongs to.

    The segment a Fast DDS /dev/shm file belongs to: ``fastrtps_X`` for ``fastrtps_X``,
    ``fastrtps_X_el``/``_sl`` (its lock files) and ``sem.fastrtps_X_mutex`` (its semaphore).
    """
    if name.startswith("sem."):
        name = name[4:].removesuffix("_mutex")
    for suffix in ("_el", "_sl"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def _lock_is_free(path: Path) -> bool:
    """
    Return whether nobody holds the Fast DDS lock file ``path``.

    True if nobody holds the Fast DDS lock file ``path`` (a live segment's owner keeps an
    flock on it); the probe lock is released at once.
    """
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops the probe lock
    return True


def clean_dead_shm(shm_dir: Path = SHM_DIR, min_age_s: float = 2.0) -> list[str]:
    """
    Remove the /dev/shm files of Fast DDS participants that are dead (a SIGKILLed run's).

    A segment counts as dead only if no live process has any of its files open or mapped
    (/proc/*/fd, /proc/*/maps), nobody holds its ``_el`` lock, and all its files are older than
    ``min_age_s`` (a participant being created right now is left alone). Returns the removed
    names. ``metastable-walk`` calls this at start-up, so a run cleans up what killed runs left
    (what ``fastdds shm clean`` does; that tool is not in the pip wheels).
    """
    import time

    d = Path(shm_dir)
    try:
        names = [p.name for p in d.iterdir() if p.name.startswith(_FASTDDS_PREFIXES)]
    except OSError:
        return []
    if not names:
        return []
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(_shm_group(n), []).append(n)
    held = _open_shm_files(shm_dir=d)
    now = time.time()
    removed = []
    for base, members in sorted(groups.items()):
        if any(m in held for m in members):
            continue
        try:
            if any(now - (d / m).stat().st_mtime < min_age_s for m in members):
                continue
        except OSError:
            continue
        if (d / f"{base}_el").exists() and not _lock_is_free(d / f"{base}_el"):
            continue
        for m in sorted(members):
            try:
                (d / m).unlink()
                removed.append(m)
            except OSError:
                pass
    return removed
