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
Which process published a message: publisher GIDs at the application level.

Any process on a run's domain can publish on its topics. SROS2 would stop that at the DDS level,
but the Fast DDS in the pip wheels is built without the security plugins (docs/ros.md), so the
run decides at the application level which messages are its own:

- every node process of a run writes the GIDs of its publishers to a file in the run's *trust
  folder* (:func:`write_trust_file`; the runner names the folder in ``METASTABLE_TRUST_DIR``)
  before it publishes anything. The folder is the runner's own, on the local file system: a
  stranger on the DDS domain cannot write there;
- the recorder and the runner take every message together with its publisher's GID
  (:class:`GidTap`) and keep the messages of trusted publishers; everything else is *foreign*,
  recorded apart and counted (metastable_launch.recorder).

rclpy 7.1 (Jazzy) hands a subscription callback no publisher GID, and its EventsExecutor no
message info at all, so :class:`GidTap` takes messages itself through
``rcl_take_serialized_message``
(ctypes on the librcl of the venv); :func:`publisher_gid` asks rmw for a publisher's GID. The GID
is the 16-byte DDS writer GUID that ``Node.get_publishers_info_by_topic`` also reports.
"""

from __future__ import annotations

import ctypes
import json
import os
import sys
import time
from pathlib import Path

TRUST_ENV = "METASTABLE_TRUST_DIR"
GID_SIZE = 16
_RCL_RET_OK = 0
_RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


class _Allocator(ctypes.Structure):
    _fields_ = [
        ("allocate", ctypes.c_void_p),
        ("deallocate", ctypes.c_void_p),
        ("reallocate", ctypes.c_void_p),
        ("zero_allocate", ctypes.c_void_p),
        ("state", ctypes.c_void_p),
    ]


class _Uint8Array(ctypes.Structure):  # rcutils_uint8_array_t = rmw_serialized_message_t
    _fields_ = [
        ("buffer", ctypes.POINTER(ctypes.c_uint8)),
        ("buffer_length", ctypes.c_size_t),
        ("buffer_capacity", ctypes.c_size_t),
        ("allocator", _Allocator),
    ]


class _Gid(ctypes.Structure):  # rmw_gid_t (RMW_GID_STORAGE_SIZE = 16 in Jazzy)
    _fields_ = [
        ("implementation_identifier", ctypes.c_char_p),
        ("data", ctypes.c_uint8 * GID_SIZE),
    ]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [
        ("source_timestamp", ctypes.c_int64),
        ("received_timestamp", ctypes.c_int64),
        ("publication_sequence_number", ctypes.c_uint64),
        ("reception_sequence_number", ctypes.c_uint64),
        ("publisher_gid", _Gid),
        ("from_intra_process", ctypes.c_bool),
    ]


_LIBS = None


def _libs():
    """librcl, librcutils and the rmw implementation of the venv, with the signatures used here."""
    global _LIBS
    if _LIBS is None:
        import rclpy  # noqa: F401 - loads the libraries (the bootstrapper set LD_LIBRARY_PATH)

        lib = Path(sys.prefix) / "lib"

        def load(name):
            for cand in (lib / name, Path(name)):
                try:
                    return ctypes.CDLL(str(cand))
                except OSError:
                    continue
            raise RuntimeError(
                f"cannot load {name} (needed to tell the run's own publishers from others)"
            )

        rcl, rcutils, rmw = (
            load("librcl.so"),
            load("librcutils.so"),
            load("librmw_fastrtps_cpp.so"),
        )
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_uint8_array_init.argtypes = [
            ctypes.POINTER(_Uint8Array),
            ctypes.c_size_t,
            ctypes.POINTER(_Allocator),
        ]
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Uint8Array)]
        rcl.rcl_take_serialized_message.argtypes = [
            ctypes.c_void_p,
            ctypes.POINTER(_Uint8Array),
            ctypes.POINTER(_MessageInfo),
            ctypes.c_void_p,
        ]
        rcl.rcl_publisher_get_rmw_handle.argtypes = [ctypes.c_void_p]
        rcl.rcl_publisher_get_rmw_handle.restype = ctypes.c_void_p
        rmw.rmw_get_gid_for_publisher.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Gid)]
        _LIBS = (rcl, rcutils, rmw)
    return _LIBS


def publisher_gid(publisher) -> str:
    """Return the GID of an rclpy Publisher as 32 hex digits."""
    rcl, _, rmw = _libs()
    gid = _Gid()
    with publisher.handle:
        h = rcl.rcl_publisher_get_rmw_handle(publisher.handle.pointer)
        if not h or rmw.rmw_get_gid_for_publisher(h, ctypes.byref(gid)) != _RCL_RET_OK:
            raise RuntimeError(f"no GID for the publisher of {publisher.topic_name}")
    return bytes(gid.data).hex()


def node_publisher_gids(node) -> dict:
    """{GID hex: topic} of every publisher of ``node`` (loop topics, /rosout, parameter events)."""
    return {publisher_gid(p): p.topic_name for p in node.publishers}


class GidTap:
    """
    Take the messages of rclpy subscriptions with their publisher GIDs, bypassing the executor.

    The subscriptions must belong to a node that is *not* added to any executor (else the executor
    takes the messages first). :meth:`take` returns every message waiting on one subscription as
    (wire bytes, receive time [ns, system clock], publisher GID hex).
    """

    def __init__(self):
        rcl, rcutils, _ = _libs()
        self._rcl = rcl
        self._rcutils = rcutils
        self._alloc = rcutils.rcutils_get_default_allocator()
        self._buf = _Uint8Array()
        if (
            rcutils.rcutils_uint8_array_init(ctypes.byref(self._buf), 0, ctypes.byref(self._alloc))
            != 0
        ):
            raise RuntimeError("cannot allocate a serialized-message buffer")
        self._info = _MessageInfo()

    def take(self, subscription, limit: int = 100_000) -> list:
        out = []
        buf, info = self._buf, self._info
        with subscription.handle:
            ptr = subscription.handle.pointer
            for _ in range(limit):
                rc = self._rcl.rcl_take_serialized_message(
                    ptr, ctypes.byref(buf), ctypes.byref(info), None
                )
                if rc != _RCL_RET_OK:
                    break
                out.append(
                    (
                        ctypes.string_at(buf.buffer, buf.buffer_length),
                        int(info.received_timestamp),
                        bytes(info.publisher_gid.data).hex(),
                    )
                )
        return out

    def close(self) -> None:
        if self._buf is not None:
            self._rcutils.rcutils_uint8_array_fini(ctypes.byref(self._buf))
            self._buf = None


# --------------------------------------------------------------------------------------------
# the trust folder
# --------------------------------------------------------------------------------------------


def write_trust_file(node, folder=None) -> Path | None:
    """
    Write ``<folder>/<node name>.json`` with the GIDs of ``node``'s publishers (atomically).

    ``folder`` defaults to ``$METASTABLE_TRUST_DIR``; without either nothing is written (a node
    started by hand). Call it after the node created its publishers and before it publishes.
    """
    folder = folder or os.environ.get(TRUST_ENV)
    if not folder:
        return None
    d = Path(folder)
    doc = {
        "node": node.get_name(),
        "namespace": node.get_namespace(),
        "pid": os.getpid(),
        "publishers": node_publisher_gids(node),
    }
    tmp = d / f".{node.get_name()}.json.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, d / f"{node.get_name()}.json")
    return d / f"{node.get_name()}.json"


class TrustList:
    """
    The run's own publishers: the GIDs in the trust folder's files of the expected nodes.

    ``complete`` once every expected node has written its file. ``extra`` GIDs (the reader's own
    process, in-process nodes) are trusted from the start; ``checked=True`` with no folder: only
    the GIDs added to ``gids``. Without folder, GIDs or ``checked``, nothing can be checked: every
    publisher is trusted and ``checked`` is False.
    """

    def __init__(self, folder=None, expect=(), extra=(), checked: bool | None = None):
        self.folder = Path(folder) if folder else None
        self.expect = tuple(expect)
        self.gids = set(extra)
        self._checked = (
            (self.folder is not None or bool(self.gids)) if checked is None else bool(checked)
        )
        self.nodes = {}
        self._last_scan = 0.0
        self.refresh(force=True)

    @property
    def checked(self) -> bool:
        return self._checked

    @property
    def complete(self) -> bool:
        return self.folder is None or all(n in self.nodes for n in self.expect)

    def refresh(self, force: bool = False) -> None:
        if self.folder is None or (self.complete and not force):
            return
        now = time.monotonic()
        if not force and now - self._last_scan < 0.005:
            return
        self._last_scan = now
        for f in self.folder.glob("*.json"):
            try:
                doc = json.loads(f.read_text())
                pubs = doc["publishers"]
                name = str(doc["node"])
            except (OSError, ValueError, KeyError, TypeError):
                continue  # half-written or foreign junk: not trusted
            if isinstance(pubs, dict):
                self.nodes[name] = sorted(pubs)
                self.gids.update(str(g) for g in pubs)

    def trusted(self, gid: str) -> bool | None:
        """True/False, or None while the list is incomplete and ``gid`` is not (yet) in it."""
        if not self._checked:
            return True
        if gid in self.gids:
            return True
        self.refresh()
        if gid in self.gids:
            return True
        return False if self.complete else None
