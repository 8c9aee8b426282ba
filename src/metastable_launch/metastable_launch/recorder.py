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
metastable-record: record the step loop's wire bytes into a rosbag2 directory (MCAP storage).

Subscriptions are ``raw=True``, so the bytes written are exactly the CDR bytes on the wire. The
directory is what ``ros2 bag record -s mcap`` writes: ``metadata.yaml`` (rosbag2 version 9) and
``<name>.mcap`` with header profile ``ros2``, ros2msg schemas built from the installed .msg files
(:mod:`metastable_launch.msgdefs`), ``cdr`` message encoding and zstd-compressed chunks (level
:data:`ZSTD_LEVEL`), written by rosbags' rosbag2 Writer.

Messages are taken every ``poll_period_s`` (20 ms): everything waiting, in receive order, then the
viewer topics of the motions among them, all at once (a poll during a walk holds several steps).

Crash safety: every poll that took messages ends by closing the open chunk and flushing the file
(and a timer does so at least every ``flush_period_s``); metadata.yaml is written at start and
rewritten every second. A recorder killed with SIGKILL therefore leaves every message of every
poll before the kill in complete chunks (all but the last ~20 ms);
:func:`metastable.recording.read_recording` reads such a file and
:func:`metastable.recording.recover_recording` rewrites it as a complete bag. SIGINT/SIGTERM (also
sent by the kernel when the runner dies, via PR_SET_PDEATHSIG) drain the queues and close the
bag properly.
"""

from __future__ import annotations

import argparse
import functools
import io
import os
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np

from metastable.online import names
from metastable_node_common import provenance, runtime

from . import msgdefs, topics as T

FOREIGN_PREFIX = names.FOREIGN_PREFIX  # messages of publishers that are not the run's own

INFINITE = (9223372036, 854775807)  # rosbag2's "infinite" duration (sec, nsec)

#: Most steps whose viewer topics are encoded at once (~3 MB of records at 100 Hz): a poll during a
#: walk holds a few steps, a recorder that joins late gets the publishers' history in one poll.
MOTIONS_PER_WRITE = 64


def _qos_for_metadata(kind: str, depth: int):
    """Return the rosbags Qos of a QoS kind (metastable.online.names.QOS) for metadata.yaml."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    spec = names.QOS[kind]
    inf = QosTime(*INFINITE)
    rel = QosReliability.RELIABLE if spec.reliability == "reliable" else QosReliability.BEST_EFFORT
    dur = (
        QosDurability.TRANSIENT_LOCAL
        if spec.durability == "transient_local"
        else QosDurability.VOLATILE
    )
    return Qos(
        QosHistory.KEEP_ALL if spec.keep_all else QosHistory.KEEP_LAST,
        spec.resolved_depth(depth),
        rel,
        dur,
        inf,
        inf,
        QosLiveliness.AUTOMATIC,
        inf,
        False,
    )


def stamp_ns(data: bytes) -> int:
    """
    Return the header stamp (or the Clock's time) of a CDR message that starts with one.

    Parameters
    ----------
    data : bytes
        CDR bytes (4-byte encapsulation header, then ``builtin_interfaces/Time``).

    Returns
    -------
    int
        Sim time [ns], at least 0.

    """
    sec = int.from_bytes(data[4:8], "little", signed=True)
    nsec = int.from_bytes(data[8:12], "little")
    return max(0, sec * 1_000_000_000 + nsec)


def _rosbag2_channel_metadata(storage):
    """
    Make rosbags' MCAP storage write channel metadata as rosbag2 (Jazzy) does.

    Make rosbags' MCAP storage write channel metadata as rosbag2 (Jazzy) does: the offered QoS
    profiles *and* ``topic_type_hash`` (the RIHS01 hash of the type).
    """
    from io import BytesIO
    from rosbags.rosbag2 import storage_mcap as sm

    def add_connection(connection, offered_qos_profiles: str) -> None:
        meta = BytesIO()
        for k, v in (
            ("offered_qos_profiles", offered_qos_profiles),
            ("topic_type_hash", connection.digest or ""),
        ):
            sm.write_string(meta, k)
            sm.write_string(meta, v)
        storage.channels.append(
            sm.Channel(
                connection.id,
                connection.msgtype,
                connection.topic,
                connection.ext.serialization_format,
                meta.getvalue(),
            )
        )
        storage.channel_stats[connection.id] = 0
        sm.write_channel(storage.chunk.bio, storage.channels[-1], storage.schemas)

    orig_close = storage.close

    def close(version, metadata: str) -> None:  # the summary's copy of metadata.yaml
        orig_close(version, metadata.replace("ros_distro: rosbags", f"ros_distro: {ROS_DISTRO}"))

    storage.add_connection = add_connection
    storage.close = close


ROS_DISTRO = "jazzy"

# an MCAP Message record: opcode, record length, channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQHIQQ")
_RECORD_DTYPE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)
assert _RECORD_DTYPE.itemsize == _RECORD_HEAD.size == 31


#: zstd level of the chunks: -3, what the MCAP C++ writer (rosbag2's MCAP storage plugin) calls
#: its Fast level (Default is 1, zstd's own default 3). On 300 chunks of a recorded walk (141 MB):
#: 1,251 MB/s at ratio 2.53, against 703 MB/s at 2.71 for level 1 and 443 MB/s at 2.74 for 3; so
#: 43 % less compression time than level 1 for 7 % larger files. Compression was a quarter of the
#: recorder's CPU time in a walk (py-spy), and the recorder shares two cores with the loop.
ZSTD_LEVEL = -3


def _use_zstd_level(storage, level: int = ZSTD_LEVEL):
    """
    Have rosbags' MCAP storage compress its chunks at zstd ``level``; return a reusable context.

    Nothing changes for a storage that does not compress with zstd (None is returned). The
    context (for :meth:`BagWriter._close_chunk`, which saves a new context a chunk) is returned
    only if its frames are the storage's own, checked on a probe; else None.
    """
    from rosbags.rosbag2 import storage_mcap as sm

    zstd = getattr(sm, "zstd", None)
    if getattr(storage, "compression", None) != "zstd" or zstd is None:
        return None
    storage.compressor = functools.partial(zstd.compress, level=level)
    try:
        comp = zstd.ZstdCompressor(level=level)
        probe = bytes(range(256)) * 8
        comp.set_pledged_input_size(len(probe))
        same = comp.compress(probe, mode=comp.FLUSH_FRAME) == storage.compressor(probe)
    except (AttributeError, TypeError, ValueError):
        return None
    return comp if same else None


def _fast_append_possible(writer) -> bool:
    """Whether :meth:`BagWriter._append` knows this rosbags writer's internals (else: its API)."""
    from rosbags.rosbag2.enums import CompressionMode

    st = writer.storage
    chunk = getattr(st, "chunk", None)
    return (
        writer.compression_mode != CompressionMode.MESSAGE
        and all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp"))
        and all(
            hasattr(st, a)
            for a in (
                "channel_stats",
                "message_start_time",
                "message_end_time",
                "close_chunk",
                "bio",
                "chunks",
                "compressor",
                "compression",
            )
        )
        and all(
            hasattr(chunk, a) for a in ("bio", "msgs", "message_start_time", "message_end_time")
        )
    )


class BagWriter:
    """
    rosbags' rosbag2 Writer (v9, MCAP, zstd chunks) plus chunk flushing and early metadata.

    Parameters
    ----------
    path : path
        Bag directory to create (must not exist).
    topic_table : sequence of (topic, type, QoS kind)
        The topics (recorded names) and their types; QoS kinds of
        :data:`metastable.online.names.QOS`.
    depth : int
        Keep-last depth of the step QoS [messages], for the metadata.
    custom_data : dict, optional
        ``custom_data`` entries of metadata.yaml.
    batched : bool
        Write records in batches with rosbags' bookkeeping done here (the default); False: through
        rosbags' ``Writer.write`` message by message, the reference the batches are checked
        against (the same bytes).

    Attributes
    ----------
    counts : dict
        Messages written per topic.
    foreign_publishers : dict
        Messages written per foreign publisher GID.

    """

    def __init__(
        self,
        path,
        topic_table=T.LOOP_TOPICS,
        depth: int = T.STEP_QOS_DEPTH,
        custom_data: dict | None = None,
        batched: bool = True,
    ):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

        self.path = Path(path)
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for k, v in (custom_data or {}).items():
            self.writer.set_custom_data(str(k), str(v))
        self.writer.open()
        _rosbag2_channel_metadata(self.writer.storage)
        zstd_context = _use_zstd_level(self.writer.storage)
        self.connections = {}
        for topic, msgtype, kind in topic_table:
            self.connections[topic] = self.writer.add_connection(
                topic,
                msgtype,
                msgdef=msgdefs.msgdef(msgtype),
                rihs01=msgdefs.rihs01(msgtype),
                serialization_format="cdr",
                offered_qos_profiles=[_qos_for_metadata(kind, depth)],
            )
        self.counts = {t: 0 for t in self.connections}
        self._types = {topic: (msgtype, kind) for topic, msgtype, kind in topic_table}
        self._depth = depth
        self.foreign_publishers: dict = {}  # GID hex -> messages
        self.unflushed = 0
        self.closed = False
        storage = self.writer.storage
        self._can_flush = all(hasattr(storage, a) for a in ("close_chunk", "bio", "chunk"))
        self._fast = bool(batched) and _fast_append_possible(self.writer)
        self._zstd = zstd_context if self._fast else None
        self.write_metadata()

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """
        Write one message of the run's own publishers.

        Parameters
        ----------
        topic : str
            Recorded (root-namespace) name.
        log_time_ns : int
            Log time [ns] (sim time).
        data : bytes
            The CDR wire bytes.

        """
        if not self._fast:
            self.writer.write(self.connections[topic], int(log_time_ns), data)
            self.counts[topic] += 1
            self.unflushed += 1
            return
        t = int(log_time_ns)
        self._append(
            _RECORD_HEAD.pack(0x05, 22 + len(data), self.connections[topic].id, 0, t, t) + data,
            ((topic, [t], [0]),),
            t,
            t,
        )

    def write_samples(self, stamps_ns, blocks) -> None:
        """
        Write K samples of several topics, interleaved sample by sample.

        Writes ``blocks[0][1][i], blocks[1][1][i], ...`` for i = 0..K-1, all with log time
        ``stamps_ns[i]``: the same bytes as that many :meth:`write` calls, built at once.

        Parameters
        ----------
        stamps_ns : array_like of int, shape (K,)
            Log time of each sample [ns] (sim time).
        blocks : sequence of (topic, ndarray of uint8, shape (K, L))
            Per topic its K serialised messages, all of one length L (a fixed layout).

        """
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        k = stamps.size
        if k == 0:
            return
        for topic, buf in blocks:
            if buf.shape[0] != k or buf.dtype != np.uint8:
                raise ValueError(
                    f"{topic}: expected {k} rows of uint8, got {buf.shape} {buf.dtype}"
                )
        if not self._fast:
            for i in range(k):
                for topic, buf in blocks:
                    self.write(topic, int(stamps[i]), buf[i].tobytes())
            return
        row = sum(_RECORD_DTYPE.itemsize + buf.shape[1] for _, buf in blocks)
        i = 0
        while i < k:
            # the samples that fit in the open chunk, at once; the one whose records take it past
            # 1 MiB message by message (the chunk closes after that message, as rosbags' does)
            n = min(k - i, (2**20 - self.writer.storage.chunk.bio.tell()) // row)
            if n > 0:
                self._append_rows(stamps[i: i + n], [(t, buf[i: i + n]) for t, buf in blocks])
                i += n
            if i < k:
                for topic, buf in blocks:
                    self.write(topic, int(stamps[i]), buf[i].tobytes())
                i += 1

    def _append_rows(self, stamps: np.ndarray, blocks) -> None:
        """Append the records of K samples (:meth:`write_samples`) to the open chunk at once."""
        k = stamps.size
        parts, starts, row = [], [], 0
        for topic, buf in blocks:
            head = np.zeros(k, dtype=_RECORD_DTYPE)
            head["opcode"] = 0x05
            head["length"] = 22 + buf.shape[1]
            head["channel"] = self.connections[topic].id
            head["log_time"] = stamps
            head["publish_time"] = stamps
            parts += [head.view(np.uint8).reshape(k, _RECORD_DTYPE.itemsize), buf]
            starts.append(row)
            row += _RECORD_DTYPE.itemsize + buf.shape[1]
        times = stamps.tolist()
        self._append(
            np.hstack(parts).tobytes(),
            [
                (topic, times, range(start, start + k * row, row))
                for (topic, _), start in zip(blocks, starts)
            ],
            min(times),
            max(times),
        )

    def write_motions(self, encoder, motions) -> None:
        """
        Write the viewer topics of several StepMotions: their samples, then their markers.

        ``encoder`` is a :class:`metastable_launch.viewer.ViewerEncoder`; the bytes are those of
        writing each of ``encoder.motions(motions)`` with :meth:`write`, in that order.
        """
        if not motions:
            return
        if not self._fast:
            for topic, t, raw in encoder.motions(motions):
                self.write(topic, t, raw)
            return
        stamps, blocks, markers = encoder.motions_samples(motions)
        self.write_samples(stamps, blocks)
        for marker in markers:
            self.write(*marker)

    def _append(self, records: bytes, entries, lo: int, hi: int) -> None:
        """
        Append message records to the open chunk with rosbags' bookkeeping.

        ``entries`` are (topic, log times, offsets of the records in ``records``) per topic;
        ``lo`` and ``hi`` the least and the greatest log time [ns]. What rosbags'
        ``Writer.write`` and its MCAP storage's ``write`` record message by message (chunk index,
        time ranges, counts; a chunk closes past 1 MiB), without their per-message cost (a linear
        search of the connections and a BytesIO per record). The chunk's message index lists
        each channel's records in write order, as rosbags does.
        """
        w = self.writer
        st = w.storage
        chunk = st.chunk
        base = chunk.bio.tell()
        chunk.bio.write(records)
        for topic, times, offsets in entries:
            cid = self.connections[topic].id
            chunk.msgs[cid].extend(zip(times, (base + off for off in offsets)))
            n = len(times)
            st.channel_stats[cid] += n
            w.counts[cid] += n
            self.counts[topic] += n
            self.unflushed += n
        st.message_start_time = min(lo, st.message_start_time)
        st.message_end_time = max(hi, st.message_end_time)
        chunk.message_start_time = min(lo, chunk.message_start_time)
        chunk.message_end_time = max(hi, chunk.message_end_time)
        w.min_timestamp = min(lo, w.min_timestamp)
        w.max_timestamp = max(hi, w.max_timestamp)
        if chunk.bio.tell() > 2**20:
            self._close_chunk()

    def _close_chunk(self) -> None:
        """
        Close the open chunk: what rosbags' MCAP storage ``close_chunk`` writes, byte for byte.

        The Chunk record, a MessageIndex record per channel and the ChunkIndex kept for the
        summary; the message indexes built from arrays instead of two writes per message.
        """
        from collections import defaultdict

        from rosbags.rosbag2 import storage_mcap as sm

        st = self.writer.storage
        chunk = st.chunk
        body = chunk.bio.getvalue()
        if self._zstd is not None:  # the same frame as zstd.compress, without a new context
            self._zstd.set_pledged_input_size(len(body))
            compressed = self._zstd.compress(body, mode=self._zstd.FLUSH_FRAME)
        else:
            compressed = st.compressor(body)
        comp = st.compression.encode()
        rec = b"".join(
            (
                struct.pack(
                    "<QQQI", chunk.message_start_time, chunk.message_end_time, len(body), 0
                ),
                struct.pack("<I", len(comp)),
                comp,
                struct.pack("<Q", len(compressed)),
                compressed,
            )
        )
        chunk_start = st.bio.tell()
        st.bio.write(b"\x06" + struct.pack("<Q", len(rec)) + rec)
        chunk_end = chunk_start + 9 + len(rec)
        offsets, records, pos = [], [], chunk_end
        for cid, msgs in chunk.msgs.items():
            offsets.append(struct.pack("<HQ", cid, pos))
            index = np.asarray(msgs, dtype="<u8").reshape(-1).tobytes()
            records.append(b"\x07" + struct.pack("<QHI", 6 + len(index), cid, len(index)) + index)
            pos += 15 + len(index)
        st.bio.write(b"".join(records))
        summary = io.BytesIO()
        summary.write(
            b"".join(
                (
                    struct.pack(
                        "<QQQQI",
                        chunk.message_start_time,
                        chunk.message_end_time,
                        chunk_start,
                        chunk_end - chunk_start,
                        len(offsets) * 10,
                    ),
                    *offsets,
                    struct.pack("<QI", pos - chunk_end, len(comp)),
                    comp,
                    struct.pack("<QQ", len(compressed), len(body)),
                )
            )
        )
        st.chunks.append(summary)
        st.chunk = sm.PendingChunk(2**63 - 1, 0, io.BytesIO(), defaultdict(list))

    def write_foreign(self, topic: str, log_time_ns: int, data: bytes, gid: str) -> None:
        """
        Record a message of a foreign publisher on ``/_foreign<topic>``.

        Record a message of a publisher that is not the run's own on ``/_foreign<topic>``, apart
        from the run's messages (readers never mix them in) but kept as evidence.
        """
        ftopic = FOREIGN_PREFIX + topic
        if ftopic not in self.connections:
            msgtype, kind = self._types[topic]
            self.connections[ftopic] = self.writer.add_connection(
                ftopic,
                msgtype,
                msgdef=msgdefs.msgdef(msgtype),
                rihs01=msgdefs.rihs01(msgtype),
                serialization_format="cdr",
                offered_qos_profiles=[_qos_for_metadata(kind, self._depth)],
            )
            self.counts[ftopic] = 0
        self.write(ftopic, log_time_ns, data)
        self.foreign_publishers[gid] = self.foreign_publishers.get(gid, 0) + 1

    def set_provenance(self, trust) -> None:
        """Note in custom_data how the messages were attributed (see the provenance module)."""
        w = self.writer
        w.set_custom_data("provenance", "publisher GIDs checked" if trust.checked else "unchecked")
        w.set_custom_data("trusted_publishers", ",".join(sorted(trust.gids)))
        w.set_custom_data(
            "foreign_publishers",
            ",".join(f"{g}:{n}" for g, n in sorted(self.foreign_publishers.items())),
        )

    def flush(self) -> None:
        """Close the open chunk (if any) and flush the file: what is written survives a kill."""
        st = self.writer.storage
        if st is None:
            return
        if self._can_flush:
            if st.chunk.msgs:  # only chunks with messages (the first one also carries the schemas)
                self._close_chunk() if self._fast else st.close_chunk()
            st.bio.flush()
        self.unflushed = 0

    def _metadata_text(self) -> str:
        """metadata.yaml as rosbags' Writer.close writes it, for the bag as far as written."""
        import yaml
        from rosbags.rosbag2.metadata import dump_qos_v9

        w = self.writer
        count = sum(w.counts.values())
        start = w.min_timestamp if count else 0
        duration = max(0, w.max_timestamp - w.min_timestamp) if count else 0
        name = f"{self.path.name}.mcap"
        meta = {
            "rosbag2_bagfile_information": {
                "version": 9,
                "storage_identifier": "mcap",
                "relative_file_paths": [name],
                "duration": {"nanoseconds": duration},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": count,
                "topics_with_message_count": [
                    {
                        "topic_metadata": {
                            "name": c.topic,
                            "type": c.msgtype,
                            "serialization_format": c.ext.serialization_format,
                            "offered_qos_profiles": dump_qos_v9(c.ext.offered_qos_profiles),
                            "type_description_hash": c.digest,
                        },
                        "message_count": w.counts[c.id],
                    }
                    for c in w.connections
                ],
                "compression_format": "",
                "compression_mode": "",
                "files": [
                    {
                        "path": name,
                        "starting_time": {"nanoseconds_since_epoch": start},
                        "duration": {"nanoseconds": duration},
                        "message_count": count,
                    }
                ],
                "custom_data": dict(w.custom_data) or None,
                "ros_distro": ROS_DISTRO,
            }
        }
        # libyaml's emitter: ~3 ms for a bag of 20 topics, where ruamel's takes ~50 ms (the file
        # is rewritten every second while recording); rosbags writes the final one on close
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        return yaml.dump(meta, Dumper=dumper, default_flow_style=False, sort_keys=False)

    def write_metadata(self) -> None:
        """Rewrite metadata.yaml for the bag as written so far (atomically)."""
        if self.closed:
            return
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(self._metadata_text())
        tmp.replace(self.path / "metadata.yaml")

    def set_custom(self, key: str, value) -> None:
        """Set one ``custom_data`` entry of metadata.yaml (a string)."""
        self.writer.custom_data[str(key)] = str(value)

    def close(self) -> None:
        """Close the bag: last chunk, summary, footer and the final metadata.yaml."""
        if not self.closed:
            if self.writer.storage is None:  # never opened
                self.closed = True
                return
            self.writer.close()  # final chunk, summary, footer and the final metadata.yaml
            self.closed = True
            meta = self.path / "metadata.yaml"  # rosbags writes ros_distro: rosbags
            meta.write_text(
                meta.read_text().replace("ros_distro: rosbags", f"ros_distro: {ROS_DISTRO}")
            )


def make_recorder_node(
    out_dir,
    *,
    namespace: str = "",
    topic_table=None,
    depth: int = T.STEP_QOS_DEPTH,
    flush_period_s: float = 0.1,
    custom_data: dict | None = None,
    node_name: str = "metastable_recorder",
    context=None,
    trust=None,
    poll_period_s: float = 0.02,
):
    """
    Create the recorder node of a run.

    Messages are taken with their publisher GID (:class:`metastable_node_common.provenance.GidTap`,
    every ``poll_period_s``). ``trust`` (a :class:`~metastable_node_common.provenance.TrustList`)
    says which publishers are the run's own: their messages go to the loop topics, every other
    publisher's to ``/_foreign<topic>`` (stable name, logged at the run's latest sim time; never
    turned into viewer topics); messages of publishers not yet known are held until the list is
    complete. ``trust=None``: every publisher counts as the run's own (unchecked).

    Topics are recorded under their root-namespace names whatever namespace isolates the run
    (:func:`metastable_launch.topics.recorded_name`), with sim-time log times (the message's header
    stamp; the latest sim time for messages without one), as rosbag2 records under use_sim_time.
    Each ``biped/motion`` message of the run's own simulator is also written as the viewer topics
    /joint_states, /tf and /terrain/markers (:mod:`metastable_launch.viewer`), and /tf_static once
    its robot description is known.

    Parameters
    ----------
    out_dir : path
        Bag directory to create (must not exist).
    namespace : str
        The run's namespace ('' = root).
    topic_table : sequence of (topic, type, QoS kind), optional
        Absolute topics to record instead of the run's loop topics.
    depth : int
        Keep-last depth of the step QoS [messages].
    flush_period_s : float
        Longest time between chunk flushes [s] (and the status period).
    custom_data : dict, optional
        ``custom_data`` of metadata.yaml (``namespace`` is added).
    node_name : str
        Name of the node.
    context : rclpy.context.Context, optional
        Context of the node (default: the global one).
    trust : metastable_node_common.provenance.TrustList, optional
        The run's own publishers.
    poll_period_s : float
        Period of taking messages from the subscriptions [s]; each poll ends with a flush.

    Returns
    -------
    rclpy.node.Node
        The recorder; ``close()`` closes the bag, ``destroy_node()`` also its tap node.

    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.node import Node

    from . import viewer

    ns = T.validate_namespace(namespace)
    table = T.loop_topics(ns) if topic_table is None else tuple(topic_table)
    state_topic = T.resolve(names.STATE, ns)
    ahead_topic = T.resolve(names.SLOPES_AHEAD, ns)
    motion_topic = T.resolve(names.MOTION, ns)
    description_topic = T.resolve(names.ROBOT_DESCRIPTION, ns)
    unstamped = {T.resolve(names.DIAGNOSTICS, ns), description_topic}
    # the simulator's own time: the stamps of these topics define the run's sim time; every other
    # stamped message of the run echoes a stamp it was given (terrain, policy), so its log time is
    # never later than that (a forged far-future stamp echoed by a node must not stretch the bag)
    clock_names = {names.recorded(n) for n in (names.STATE, names.CLOCK)}
    clock_topics = {t for t, _, _ in table if T.recorded_name(t, ns) in clock_names}
    custom = {"namespace": ns or "/", **(custom_data or {})}
    recorded = [(T.recorded_name(t, ns), ty, k) for t, ty, k in table]
    if any(t == motion_topic for t, _, _ in table):
        recorded += [(t.recorded, t.msgtype, t.qos) for t in names.VIEWER_TOPICS]

    class RecorderNode(Node):
        """The recorder (see :func:`make_recorder_node`)."""

        def __init__(self):
            super().__init__(node_name, namespace=ns or None, context=context)
            self.bag = BagWriter(out_dir, recorded, depth, custom)
            self.trust = trust if trust is not None else provenance.TrustList()
            self.last_message = time.monotonic()
            self._last_meta = time.monotonic()
            self.sim_now = 0
            self.wall_states = [None, None, 0]  # first, last receive time [ns, wall clock], count
            self.encoder = None
            self._pending_motion = []  # CDR bytes of motions that came before the description
            self._motions = []  # motions of this poll, turned into viewer topics at its end
            self.motion_errors = 0  # motions not turned into viewer topics (kept as recorded)
            self.slopes = StepCoverage()  # steps whose slope terrain/slopes_ahead holds
            self.slopes_errors = 0
            self._pending = []  # (receive time, topic, data, gid) of publishers not known yet
            self._tap = provenance.GidTap()
            # the subscriptions live on a node no executor spins: only the tap takes their messages
            self._tap_node = rclpy.create_node(
                f"{node_name}_tap", namespace=ns or None, context=context
            )
            self.subs = []
            # topic -> (recorded name, type, stamped, state, motion, description, clock, ahead)
            self._info = {}
            for topic, msgtype, kind in table:
                sub = self._tap_node.create_subscription(
                    T.message_class(msgtype),
                    topic,
                    lambda _m: None,
                    T.qos_profile(kind, depth),
                    raw=True,
                )
                self.subs.append((topic, sub))
                self._info[topic] = (
                    T.recorded_name(topic, ns),
                    msgtype,
                    topic not in unstamped,
                    topic == state_topic,
                    topic == motion_topic,
                    topic == description_topic,
                    topic in clock_topics or not clock_topics,
                    topic == ahead_topic,
                )
            self.pub_status = self.create_publisher(
                DiagnosticArray, T.resolve(T.RECORDER_STATUS, ns), T.qos_profile("diagnostics")
            )
            self.timer = self.create_timer(flush_period_s, self._tick)
            self.poll_timer = self.create_timer(poll_period_s, self.poll)
            self.get_logger().info(
                f"recording {len(table)} topics of namespace {ns or '/'} to {self.bag.path} "
                f"({'own publishers only' if self.trust.checked else 'every publisher'})"
            )

        def poll(self) -> int:
            """
            Take and record every waiting message; returns how many.

            The viewer topics of the motions taken are written after them, all at once, and the
            file is flushed: whatever a poll took is on disk when it returns.
            """
            bag = self.bag
            if bag.closed:
                return 0
            got = []
            for topic, sub in self.subs:
                for data, t_ns, gid in self._tap.take(sub):
                    got.append((t_ns, topic, data, gid))
            if not got and not self._pending:
                return 0
            fresh = len(got)
            got.sort(key=lambda r: r[0])
            if self._pending:
                self.trust.refresh()
                if self.trust.complete or any(
                    self.trust.trusted(r[3]) is not None for r in self._pending
                ):
                    got = sorted(self._pending + got, key=lambda r: r[0])
                    self._pending = []
            for t_ns, topic, data, gid in got:
                verdict = self.trust.trusted(gid)
                if verdict is None:
                    self._pending.append((t_ns, topic, data, gid))
                elif verdict:
                    self._record(topic, t_ns, data)
                else:
                    self._record_foreign(topic, data, gid)
            motions, self._motions = self._motions, []
            for i in range(0, len(motions), MOTIONS_PER_WRITE):  # a late join's backlog: bounded
                bag.write_motions(self.encoder, motions[i: i + MOTIONS_PER_WRITE])
            if bag.unflushed:
                bag.flush()
            if fresh:
                self.last_message = time.monotonic()
            return fresh

        def _record(self, topic: str, t_recv_ns: int, data: bytes) -> None:
            """Record a message of the run's publishers: stable name, sim time, viewer topics."""
            bag = self.bag
            name, _, stamped, is_state, is_motion, is_description, is_clock, is_ahead = (
                self._info[topic]
            )
            if is_state:
                w = t_recv_ns or time.time_ns()
                ws = self.wall_states
                ws[0] = w if ws[0] is None else ws[0]
                ws[1] = w
                ws[2] += 1
            t = stamp_ns(data) if stamped else self.sim_now
            if t > self.sim_now:
                if is_clock:
                    self.sim_now = t
                else:
                    t = self.sim_now
            bag.write(name, t, data)
            if is_motion:
                self._motion(data)
            elif is_description:
                self._description(data)
            elif is_ahead:
                self._slopes_ahead(data)

        def _slopes_ahead(self, data: bytes) -> None:
            """Count the steps a recorded terrain/slopes_ahead message holds the slopes of."""
            from metastable_msgs.msg import SlopesAhead
            from rclpy.serialization import deserialize_message

            try:
                m = deserialize_message(data, SlopesAhead)
            except Exception as exc:  # noqa: BLE001 - bytes that are not the type
                self.slopes_errors += 1
                self.get_logger().error(
                    f"a terrain/slopes_ahead message is recorded but cannot be read "
                    f"({self.slopes_errors} so far): {exc}"
                )
                return
            self.slopes.add(int(m.first_step), min(len(m.slope), len(m.lookahead)))

        def _record_foreign(self, topic: str, data: bytes, gid: str) -> None:
            """
            Record a message of any other publisher apart, at the run's latest sim time.

            A message of any other publisher: kept apart at the run's latest sim time (its own
            stamp may be anything and must not shape the recording's time line).
            """
            self.bag.write_foreign(self._info[topic][0], self.sim_now, data, gid)

        def _description(self, data: bytes):
            from rclpy.serialization import deserialize_message
            from std_msgs.msg import String

            if self.encoder is not None:
                return
            self.encoder = viewer.ViewerEncoder(deserialize_message(data, String).data)
            self.bag.write(
                viewer.TF_STATIC_TOPIC, self.sim_now, self.encoder.static_tf(self.sim_now)
            )
            pending, self._pending_motion = self._pending_motion, []
            for d in pending:
                self._motion(d)

        def _motion(self, data: bytes):
            """Queue a motion for the viewer topics of this poll; one that is not valid is not."""
            if self.encoder is None:
                self._pending_motion.append(data)
                return
            try:
                self._motions.append(viewer.parse_step_motion(data))
            except ValueError as exc:
                self.motion_errors += 1
                self.bag.set_custom("viewer_skipped_motions", self.motion_errors)
                if self.motion_errors == 1 or self.motion_errors % 100 == 0:
                    self.get_logger().error(
                        f"a motion message is recorded but not turned into viewer topics "
                        f"({self.motion_errors} so far): {exc}"
                    )

        def _tick(self):
            if self.bag.closed:
                return
            if self.bag.unflushed:
                self.bag.flush()
            now = time.monotonic()
            if now - self._last_meta > 1.0:
                self._last_meta = now
                self._wall_custom()
                self.bag.write_metadata()
            self.publish_status()

        def _wall_custom(self):
            first, last, n = self.wall_states
            if n:
                self.bag.set_custom("wall_first_state_ns", first)
                self.bag.set_custom("wall_last_state_ns", last)
                self.bag.set_custom("wall_states", n)

        def publish_status(self):
            """Publish the messages written per topic (the run's names) and ``closed``."""
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            # counts under the names the run uses (the runner waits on them)
            vals = [
                KeyValue(
                    key=(ns + t) if ns and t.startswith("/") and not t.startswith(ns + "/") else t,
                    value=str(n),
                )
                for t, n in self.bag.counts.items()
            ]
            vals.append(KeyValue(key="slopes_ahead_covered", value=str(self.slopes.covered)))
            vals.append(KeyValue(key="closed", value=str(self.bag.closed).lower()))
            arr.status = [
                DiagnosticStatus(
                    level=DiagnosticStatus.OK,
                    name="metastable_recorder",
                    message=str(self.bag.path),
                    hardware_id="metastable_recorder",
                    values=vals,
                )
            ]
            self.pub_status.publish(arr)

        def matched(self) -> int:
            """Return how many recorded topics have at least one matched publisher."""
            return sum(1 for _, s in self.subs if s.get_publisher_count() > 0)

        def close(self):
            """Take what waits, file unknown publishers' messages as foreign, close the bag."""
            if not self.bag.closed:
                self.trust.refresh(force=True)  # a node's file written since the last scan
                self.poll()
                for (
                    _,
                    topic,
                    data,
                    gid,
                ) in self._pending:  # still unknown at the end: not the run's
                    self._record_foreign(topic, data, gid)
                self._pending = []
                self._wall_custom()
                self.bag.set_provenance(self.trust)
            self.bag.close()

        def destroy_node(self):
            """Destroy the tap node, free the tap's buffer, then the node itself."""
            self._tap_node.destroy_node()
            self._tap.close()
            return super().destroy_node()

    return RecorderNode()


class StepCoverage:
    """
    The steps [0, covered) that spans of step indices cover, the spans added in any order.

    The recorder adds the span of every terrain/slopes_ahead message it records (first step,
    number of slopes): ``covered`` is then the number of leading steps whose slope it holds.
    """

    def __init__(self):
        self.covered = 0
        self._beyond: dict[int, int] = {}  # first -> end of spans that start beyond ``covered``

    def add(self, first: int, n: int) -> None:
        """Add the steps [first, first + n)."""
        end = first + n
        if n <= 0 or end <= self.covered:
            return
        if first > self.covered:
            self._beyond[first] = max(end, self._beyond.get(first, end))
            return
        self.covered = end
        while True:  # spans that start within the covered steps now extend them
            joined = [f for f in self._beyond if f <= self.covered]
            if not joined:
                return
            for f in joined:
                self.covered = max(self.covered, self._beyond.pop(f))


def drain(executor, node, quiet_s: float = 0.3, max_s: float = 5.0) -> None:
    """
    Keep spinning until no message arrived for ``quiet_s`` (at most ``max_s``).

    A recorder that has received nothing yet while a publisher is matched waits up to ``max_s``
    for the first message (transient-local history still on its way after a late match).

    Parameters
    ----------
    executor : rclpy executor
        The executor spinning ``node``.
    node : rclpy.node.Node
        A recorder of :func:`make_recorder_node`.
    quiet_s : float
        Quiet time that ends the drain [s].
    max_s : float
        Longest drain [s].

    """
    start = time.monotonic()
    end = start + max_s

    def waiting_for_first() -> bool:
        return not any(node.bag.counts.values()) and node.matched() > 0

    while time.monotonic() < end and (
        time.monotonic() - max(node.last_message, start) < quiet_s or waiting_for_first()
    ):
        executor.spin_once(timeout_sec=0.02)


def parse_args(argv):
    """Parse the arguments of ``metastable-record`` (without the ROS arguments)."""
    ap = argparse.ArgumentParser(prog="metastable-record",
                                 description=__doc__.strip().splitlines()[0])
    ap.add_argument("out", help="bag directory to create (must not exist)")
    ap.add_argument("--nice", type=int, default=0,
                    help="lower the CPU priority of the recorder's main thread, where it takes "
                    "and writes the messages, by this much once it is subscribed (a recorder only "
                    "has to keep up on average; starting at full priority keeps it off the walk's "
                    "start-up path). On Linux a nice value is a thread's: the DDS library's "
                    "threads keep theirs")
    ap.add_argument(
        "--namespace", default="", help="namespace of the run whose loop topics are recorded"
    )
    ap.add_argument("--qos-depth", type=int, default=T.STEP_QOS_DEPTH)
    ap.add_argument(
        "--flush-period", type=float, default=0.1, help="longest time between flushes [s]"
    )
    ap.add_argument(
        "--custom",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="custom_data entry of metadata.yaml (repeatable)",
    )
    ap.add_argument(
        "--trust-dir",
        default="",
        help="trust folder of the run (metastable_launch.provenance): only "
        "the publishers listed there are the run's own; others are recorded as foreign",
    )
    ap.add_argument(
        "--expect",
        default="",
        help="comma-separated node names whose trust files complete the list",
    )
    return ap.parse_args(argv)


def main(args=None) -> int:
    """
    Entry point of ``metastable-record``: record until SIGINT/SIGTERM, then close the bag.

    Returns
    -------
    int
        0 closed properly; 1 an error; 2 a full or read-only disk (what was flushed is kept).

    """
    import rclpy
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else args
    opts = parse_args(remove_ros_args(argv)[1:])
    custom = dict(kv.split("=", 1) for kv in opts.custom)
    stop = {"sig": None}

    def on_signal(signum, _frame):
        stop["sig"] = signum

    rclpy.init(args=argv, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    runtime.install_stack_dump()
    node = ex = None
    rc = 0
    try:
        from rclpy.experimental import EventsExecutor

        ex = EventsExecutor()
        trust = None
        if opts.trust_dir:
            trust = provenance.TrustList(opts.trust_dir, [n for n in opts.expect.split(",") if n])
        node = make_recorder_node(
            opts.out,
            namespace=opts.namespace,
            depth=opts.qos_depth,
            flush_period_s=opts.flush_period,
            custom_data=custom,
            trust=trust,
        )
        if opts.trust_dir:
            provenance.write_trust_file(
                node, opts.trust_dir
            )  # the runner trusts the recorder's status
        if opts.nice > 0:  # subscribed and discoverable: from now on it only has to keep up
            os.nice(opts.nice)
        ex.add_node(node)
        while stop["sig"] is None and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
        drain(ex, node)
    except OSError as exc:  # a full or read-only disk: what is flushed so far stays readable
        from metastable.io.safeio import os_error_line

        print(
            f"metastable-record: error: {os_error_line(exc)}; the chunks written so far are kept "
            "(metastable inspect --recover)",
            file=sys.stderr,
        )
        rc = 2
    except Exception as exc:  # noqa: BLE001
        print(f"metastable-record: {type(exc).__name__}: {exc}", file=sys.stderr)
        rc = 1
    finally:
        runtime.close_executor(ex)
        ex = None
        if node is not None:
            try:
                node.close()
                node.publish_status()
            except Exception as exc:  # noqa: BLE001 - e.g. the disk is still full: one line
                if rc == 0:
                    print(
                        f"metastable-record: closing the bag failed: {type(exc).__name__}: {exc}",
                        file=sys.stderr,
                    )
                    rc = 2 if isinstance(exc, OSError) else 1
            finally:
                with runtime.teardown_watchdog():  # the bag is closed: only ROS is left
                    node.destroy_node()
        with runtime.teardown_watchdog():
            rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
