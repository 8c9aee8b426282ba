"""Reading walk recordings back: the per-step table and a plot (no ROS needed).

A recording is a rosbag2 directory (metadata.yaml + one .mcap) written by ``metastable-record``
/ ``metastable-walk``; a bare .mcap file works too. Complete bags are read with rosbags'
``AnyReader`` (which also checks every schema against its RIHS01 hash). A bag whose recorder was
killed has no MCAP summary; it is read record by record with the ``mcap`` stream reader up to
the last complete chunk (:func:`read_recording` does this automatically) and
:func:`recover_recording` rewrites it as a complete bag.

The per-step table joins the messages of each step by header stamp (the sim time of the
pre-impact state), never by arrival order; the step indices come from ``/biped/step_info`` of
the same stamp (recordings made before it existed: from the state's frame_id
``step/<g>/walk/<w>/walk_step/<k>``, see :func:`metastable.online.format_step_id`).

Command line: ``metastable inspect RECORDING [--plot out.png]`` (:mod:`metastable.cli.recordings`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from metastable.online import STATE_DIM, join_ns, names, parse_step_id

# the recorded (root-namespace) names of metastable.online.names
STATE_TOPIC = names.recorded(names.STATE)
STEP_INFO_TOPIC = names.recorded(names.STEP_INFO)
SLOPES_AHEAD_TOPIC = names.recorded(names.SLOPES_AHEAD)
SLOPE_TOPIC = names.recorded(names.SLOPE)
LOOKAHEAD_TOPIC = names.recorded(names.LOOKAHEAD)
CHOICE_TOPIC = names.recorded(names.CHOICE)
DISTANCE_TOPIC = names.recorded(names.DISTANCE)
FALL_TOPIC = names.recorded(names.FALL)
STATS_TOPIC = names.recorded(names.STATS)
CLOCK_TOPIC = names.recorded(names.CLOCK)
DIAGNOSTICS_TOPIC = names.recorded(names.DIAGNOSTICS)
FOREIGN_PREFIX = names.FOREIGN_PREFIX  # metastable-walk records other publishers' messages there


class RecordingError(ValueError):
    """The path is not a readable recording."""


@dataclasses.dataclass
class RawRecording:
    """Messages of a recording: topic -> list of (log_time_ns, deserialized message)."""

    path: Path
    messages: dict
    complete: bool          # False when read from a bag without summary (recorder killed)
    msgtypes: dict          # topic -> message type name
    msgdefs: dict           # message type -> (schema encoding, schema text)
    custom_data: dict
    damage: list = dataclasses.field(default_factory=list)  # one line per damaged region (read_mcap_records)

    def topic(self, name: str) -> str:
        """The recorded name of a loop topic given in the root namespace (e.g. ``/policy/choice``).

        metastable-walk runs its nodes in a namespace of their own (``/walk_<pid>/policy/choice``,
        recorded as ``custom_data.namespace``); a bag of nodes started by hand has root names.
        """
        ns = str(self.custom_data.get("namespace", "")).rstrip("/")
        if ns and ns + name in self.msgtypes:
            return ns + name
        if name in self.msgtypes:
            return name
        cands = [t for t in self.msgtypes if t.endswith(name) and not t.startswith(FOREIGN_PREFIX)]
        return cands[0] if len(cands) == 1 else name

    def get(self, name: str) -> list:
        """Messages of a loop topic (root-namespace name, see :meth:`topic`)."""
        return self.messages.get(self.topic(name), [])

    def count(self, name: str) -> int:
        """Return how many messages a loop topic has (root-namespace name)."""
        return len(self.get(name))

    def foreign(self) -> dict:
        """{topic: messages} of publishers that were not the run's own (recorded on /_foreign<topic>
        by metastable-walk; never part of the step table or the summary's counts)."""
        n = len(FOREIGN_PREFIX)
        return {t[n:]: len(v) for t, v in sorted(self.messages.items()) if t.startswith(FOREIGN_PREFIX)}

    @property
    def provenance(self) -> str:
        """'publisher GIDs checked' (metastable-walk), 'unchecked', or '' (unknown: older bags)."""
        return str(self.custom_data.get("provenance", ""))


def _mcap_file(path: Path) -> Path:
    if path.is_file():
        if path.suffix != ".mcap":
            raise RecordingError(f"{path} is not an .mcap file or a bag directory")
        return path
    if not path.is_dir():
        raise RecordingError(f"recording {path} does not exist")
    files = sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise RecordingError(f"bag directory {path} holds {len(files)} .mcap files, expected 1")
    return files[0]


STEP_TABLE_TOPICS = (STEP_INFO_TOPIC, SLOPES_AHEAD_TOPIC, STATE_TOPIC, SLOPE_TOPIC, LOOKAHEAD_TOPIC, CHOICE_TOPIC, DISTANCE_TOPIC, FALL_TOPIC,
                     STATS_TOPIC, DIAGNOSTICS_TOPIC)
"""Topics the per-step table is built from (the viewer topics, ~100 messages a step, are not read)."""


def _wanted(topic: str, topics) -> bool:
    # messages of foreign publishers (/_foreign<topic>) are always read: the summary counts them
    return topics is None or topic.startswith(FOREIGN_PREFIX) or any(topic == t or topic.endswith(t) for t in topics)


def _read_with_rosbags(path: Path, topics=None) -> RawRecording:
    from rosbags.highlevel import AnyReader

    src = path if path.is_dir() else path
    msgs, types, defs = {}, {}, {}
    with AnyReader([src]) as reader:
        for c in reader.connections:
            types[c.topic] = c.msgtype
            defs[c.msgtype] = ("ros2msg", c.msgdef.data)
        conns = [c for c in reader.connections if _wanted(c.topic, topics)]
        for conn, t, raw in reader.messages(connections=conns):
            msgs.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return RawRecording(path, msgs, True, types, defs, _custom_data(path))


def _custom_data(path: Path) -> dict:
    """custom_data of a bag directory's metadata.yaml ({} if none)."""
    meta = path / "metadata.yaml" if path.is_dir() else None
    if meta is None or not meta.is_file():
        return {}
    try:
        import yaml
        info = yaml.safe_load(meta.read_text()).get("rosbag2_bagfile_information", {})
        return dict(info.get("custom_data") or {})
    except Exception:  # noqa: BLE001 - metadata is informative only here
        return {}


MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 1, 2, 3, 4, 5, 6, 15
_MAX_OPCODE = 15


class _Bad(Exception):
    """A record that does not parse (damaged bytes)."""


@dataclasses.dataclass
class McapScan:
    """What :func:`read_mcap_records` found in an .mcap file, record by record.

    ``messages``: (channel id, log time [ns], publish time [ns], data) in file order; ``damage``:
    (start offset, end offset, reason) of every region that does not parse and is followed by
    valid data (bytes lost in the middle); ``truncated_at``: offset of an incomplete record at the
    end of the file (what a killed recorder leaves), else None; ``closed``: the data section ended
    and the footer and closing magic are present.
    """

    schemas: dict
    channels: dict
    messages: list
    damage: list
    truncated_at: int | None
    closed: bool
    size: int

    def damage_lines(self, name) -> list:
        """One line per damaged region of file ``name``: its byte offsets and why it was unreadable."""
        return [f"{name}: {b - a} damaged bytes at offsets {a}..{b} ({why}); the valid records after them were read"
                for a, b, why in self.damage]


def _u16(b, o):
    if o + 2 > len(b):
        raise _Bad("short record")
    return int.from_bytes(b[o:o + 2], "little"), o + 2


def _u32(b, o):
    if o + 4 > len(b):
        raise _Bad("short record")
    return int.from_bytes(b[o:o + 4], "little"), o + 4


def _u64(b, o):
    if o + 8 > len(b):
        raise _Bad("short record")
    return int.from_bytes(b[o:o + 8], "little"), o + 8


def _blob(b, o, n_len):
    n, o = (_u32 if n_len == 4 else _u64)(b, o)
    if o + n > len(b):
        raise _Bad("length beyond the record")
    return bytes(b[o:o + n]), o + n


def _text(b, o):
    raw, o = _blob(b, o, 4)
    try:
        return raw.decode("utf-8"), o
    except UnicodeDecodeError:
        raise _Bad("string is not UTF-8") from None


def _parse_schema(c):
    sid, o = _u16(c, 0)
    name, o = _text(c, o)
    enc, o = _text(c, o)
    data, o = _blob(c, o, 4)
    return sid, (name, enc, data)


def _parse_channel(c):
    cid, o = _u16(c, 0)
    schema_id, o = _u16(c, o)
    topic, o = _text(c, o)
    enc, o = _text(c, o)
    meta_raw, o = _blob(c, o, 4)
    meta, m = {}, 0
    while m < len(meta_raw):
        k, m = _text(meta_raw, m)
        v, m = _text(meta_raw, m)
        meta[k] = v
    return cid, {"schema_id": schema_id, "topic": topic, "encoding": enc, "metadata": meta}


def _parse_message(c):
    cid, o = _u16(c, 0)
    _, o = _u32(c, o)
    log_time, o = _u64(c, o)
    pub_time, o = _u64(c, o)
    return cid, log_time, pub_time, bytes(c[o:])


def _records(buf, start=0, end=None):
    """(opcode, content, next offset) of the records in buf[start:end]; _Bad at the first bad one."""
    end = len(buf) if end is None else end
    o = start
    while o < end:
        if o + 9 > end:
            raise _Bad("short record header")
        op = buf[o]
        n = int.from_bytes(buf[o + 1:o + 9], "little")
        if op == 0 or op > _MAX_OPCODE:
            raise _Bad(f"unknown record opcode 0x{op:02x}")
        if o + 9 + n > end:
            raise _Bad("record length beyond the end")
        yield op, buf[o + 9:o + 9 + n], o + 9 + n
        o += 9 + n


def _parse_chunk(c):
    """Schemas, channels and messages of a chunk record; _Bad if anything in it is damaged."""
    _, o = _u64(c, 0)
    _, o = _u64(c, o)
    usize, o = _u64(c, o)
    _, o = _u32(c, o)  # uncompressed CRC (0 = not computed, as rosbags writes it)
    comp, o = _text(c, o)
    data, o = _blob(c, o, 8)
    if comp == "zstd":
        import zstandard
        try:
            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=max(usize, 1))
        except zstandard.ZstdError as exc:
            raise _Bad(f"zstd: {exc}") from None
    elif comp == "lz4":
        import lz4.frame
        try:
            data = lz4.frame.decompress(data)
        except RuntimeError as exc:
            raise _Bad(f"lz4: {exc}") from None
    elif comp != "":
        raise _Bad(f"unknown chunk compression {comp!r}")
    if len(data) != usize:
        raise _Bad("chunk size does not match its header")
    out = []
    for op, content, _ in _records(data):
        if op == _OP_SCHEMA:
            out.append((op, _parse_schema(content)))
        elif op == _OP_CHANNEL:
            out.append((op, _parse_channel(content)))
        elif op == _OP_MESSAGE:
            out.append((op, _parse_message(content)))
    return out


def read_mcap_records(path) -> McapScan:
    """Read every readable record of an .mcap file, also past damage in the middle.

    Records are walked from the start. At a record that does not parse the reader searches
    forward for the next chunk (or the end of the data section) that parses completely and
    continues there; the bytes between are reported in ``damage``. An incomplete record at the
    very end is the normal trace of a killed recorder (``truncated_at``), not damage.

    Parameters
    ----------
    path : path
        The .mcap file.

    Returns
    -------
    McapScan
        Schemas, channels and messages (log time [ns], wire bytes) read, the damaged byte ranges
        and where an incomplete tail starts.

    """
    buf = Path(path).read_bytes()
    n = len(buf)
    sc = McapScan({}, {}, [], [], None, False, n)
    if buf[:8] != MCAP_MAGIC:
        sc.truncated_at = 0 if n < 8 else None
        if n >= 8:
            o = _resync(buf, 0)
            if o is None:
                raise RecordingError(f"{path} is not an MCAP file (no MCAP magic at its start)")
            sc.damage.append((0, o, "no MCAP magic at the start"))
        else:
            return sc
    else:
        o = 8
    data_end = False
    while o < n:
        if data_end and buf[o:o + 8] == MCAP_MAGIC and o + 8 == n:
            sc.closed = True
            break
        try:
            op, content, nxt = next(_records(buf, o))
            if op == _OP_CHUNK:
                items = _parse_chunk(content)
            elif op == _OP_SCHEMA:
                items = [(op, _parse_schema(content))]
            elif op == _OP_CHANNEL:
                items = [(op, _parse_channel(content))]
            elif op == _OP_MESSAGE:
                items = [(op, _parse_message(content))]
            else:
                items = []
        except _Bad as exc:
            r = _resync(buf, o + 1)
            if r is None:
                sc.truncated_at = o
                if not _looks_truncated(buf, o):
                    sc.damage.append((o, n, str(exc)))
                break
            sc.damage.append((o, r, str(exc)))
            o = r
            continue
        for kind, item in items:
            if kind == _OP_SCHEMA:
                sc.schemas.setdefault(item[0], item[1])
            elif kind == _OP_CHANNEL:
                sc.channels.setdefault(item[0], item[1])
            else:
                sc.messages.append(item)
        if op == _OP_DATA_END:
            data_end = True
        elif op == _OP_FOOTER and data_end:
            pass
        o = nxt
    return sc


def _looks_truncated(buf, o) -> bool:
    """The bad record at ``o`` is one cut short by the end of the file (not garbage)."""
    n = len(buf)
    if o + 9 > n:
        return True
    op = buf[o]
    length = int.from_bytes(buf[o + 1:o + 9], "little")
    return 1 <= op <= _MAX_OPCODE and o + 9 + length > n


def _resync(buf, start):
    """Offset >= start of the next chunk record that parses completely (or of a data-end record
    followed by valid records), else None."""
    n = len(buf)
    o = start
    while True:
        cands = [i for i in (buf.find(bytes([_OP_CHUNK]), o), buf.find(bytes([_OP_DATA_END]), o)) if i >= 0]
        if not cands:
            return None
        i = min(cands)
        if i + 9 <= n:
            length = int.from_bytes(buf[i + 1:i + 9], "little")
            if i + 9 + length <= n:
                content = buf[i + 9:i + 9 + length]
                try:
                    if buf[i] == _OP_CHUNK:
                        if length >= 8 * 3 + 4 + 4 + 8:
                            _parse_chunk(content)
                            return i
                    elif length == 4:
                        after = i + 13
                        if after == n or buf[after:after + 8] == MCAP_MAGIC or next(_records(buf, after), None):
                            return i
                except (_Bad, StopIteration):
                    pass
        o = i + 1


def _read_stream(path: Path, topics=None) -> RawRecording:
    """Record-by-record read of an .mcap (see :func:`read_mcap_records`): a bag without summary
    (recorder killed) or with damaged bytes somewhere inside; only ``topics`` if given."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    f = _mcap_file(path)
    sc = read_mcap_records(f)
    typestore = get_typestore(Stores.EMPTY)
    types, defs = {}, {}
    for ch in sc.channels.values():
        sch = sc.schemas.get(ch["schema_id"])
        if sch is None:
            continue
        name, enc, data = sch
        types[ch["topic"]] = name
        try:
            defs[name] = (enc, data.decode())
        except UnicodeDecodeError:
            continue
    regs = {}
    for name, (enc, text) in defs.items():
        if enc != "ros2msg":
            raise RecordingError(f"{f}: schema encoding {enc!r} of {name} is not supported")
        try:
            regs.update(get_types_from_msg(text, name))
        except Exception as exc:  # noqa: BLE001 - a damaged schema text
            raise RecordingError(f"{f}: schema of {name} does not parse ({exc})") from None
    typestore.register(regs)
    out = {}
    undecodable = 0
    for cid, log_time, _, data in sc.messages:
        ch = sc.channels.get(cid)
        if ch is not None and ch["topic"] in types and not _wanted(ch["topic"], topics):
            continue
        if ch is None or ch["topic"] not in types:
            undecodable += 1
            continue
        try:
            msg = typestore.deserialize_cdr(data, types[ch["topic"]])
        except Exception:  # noqa: BLE001 - bytes that survived decompression but are not the type
            undecodable += 1
            continue
        out.setdefault(ch["topic"], []).append((log_time, msg))
    for v in out.values():
        v.sort(key=lambda tm: tm[0])
    damage = sc.damage_lines(f.name)
    if undecodable:
        damage.append(f"{f.name}: {undecodable} message(s) could not be decoded (unknown channel or damaged bytes)")
    return RawRecording(Path(path), out, sc.closed and not damage, types, defs, _custom_data(Path(path)), damage)


def resolve_recording(path) -> Path:
    """Return the bag of a path: a bag directory, an .mcap file, or a run folder (``bag/``).

    Raises
    ------
    RecordingError
        When the path is none of these.

    """
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"recording {p} does not exist")
    if p.is_dir() and not any(p.glob("*.mcap")) and (p / "bag").is_dir():
        return p / "bag"
    return p


def read_recording(path, topics=None) -> RawRecording:
    """Read every message of a recording, or only those of ``topics``.

    Complete bags are read with rosbags' AnyReader (every schema checked against its RIHS01 hash);
    a bag whose recorder was killed, record by record (:func:`read_mcap_records`).

    Parameters
    ----------
    path : path
        Bag directory, .mcap file or run folder (:func:`resolve_recording`).
    topics : sequence of str, optional
        Root-namespace names (e.g. ``/policy/choice``); messages of foreign publishers
        (``/_foreign...``) are always read.

    Returns
    -------
    RawRecording
        ``messages[topic]`` = [(log time [ns], message)], the types, schemas, custom_data,
        whether the bag was complete and any damaged regions.

    Raises
    ------
    RecordingError
        The path is not a readable recording.

    """
    p = resolve_recording(path)
    _mcap_file(p)  # validates the layout
    try:
        return _read_with_rosbags(p, topics)
    except RecordingError:
        raise
    except Exception as first:  # noqa: BLE001 - e.g. no summary/footer: fall back to streaming
        try:
            rec = _read_stream(p, topics)
        except Exception as exc:  # noqa: BLE001
            raise RecordingError(f"{p} is not a readable recording: {first}; {exc}") from None
        if not rec.messages:
            raise RecordingError(f"{p} is not a readable recording: {first}")
        return rec


def recover_recording(path, out=None) -> Path:
    """Rewrite a recording (e.g. one whose recorder was killed) as a complete rosbag2 bag.

    Messages keep their log times [ns] and wire bytes; valid chunks after a damaged region are kept
    (:func:`read_mcap_records`).

    Parameters
    ----------
    path : path
        The recording to read.
    out : path, optional
        Bag directory to write, default ``<path>-recovered``; must not exist (never the source).

    Returns
    -------
    pathlib.Path
        The new bag directory.

    """
    from mcap.records import Channel, Message, Schema
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    src = resolve_recording(path)
    f = _mcap_file(src)
    dst = Path(out) if out is not None else src.with_name(src.name.removesuffix(".mcap") + "-recovered")
    if dst.exists() or dst.is_symlink():
        raise RecordingError(f"cannot recover into {dst}: it exists (the source is never overwritten)")
    if not dst.parent.is_dir():
        raise RecordingError(f"cannot recover into {dst}: folder {dst.parent} does not exist")
    sc = read_mcap_records(f)  # also past damage in the middle
    schemas = {sid: Schema(id=sid, name=name, encoding=enc, data=data) for sid, (name, enc, data) in sc.schemas.items()}
    channels = {cid: Channel(id=cid, schema_id=ch["schema_id"], topic=ch["topic"], message_encoding=ch["encoding"],
                             metadata=ch["metadata"])
                for cid, ch in sc.channels.items() if ch["schema_id"] in schemas}
    msgs = [Message(channel_id=cid, sequence=0, log_time=lt, publish_time=pt, data=data)
            for cid, lt, pt, data in sc.messages]
    ts = get_typestore(Stores.EMPTY)
    w = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        conns = {}
        for cid, ch in sorted(channels.items()):
            sc = schemas[ch.schema_id]
            text = sc.data.decode()
            ts.register(get_types_from_msg(text, sc.name))
            qos_text = ch.metadata.get("offered_qos_profiles", "")
            from rosbags.rosbag2.metadata import parse_qos
            try:
                qos = parse_qos(qos_text) if qos_text else []
            except Exception:  # noqa: BLE001
                qos = []
            conns[cid] = w.add_connection(ch.topic, sc.name, msgdef=text, rihs01=ts.hash_rihs01(sc.name),
                                          serialization_format=ch.message_encoding, offered_qos_profiles=qos)
        for m in sorted(msgs, key=lambda m: m.log_time):
            if m.channel_id in conns:
                w.write(conns[m.channel_id], m.log_time, m.data)
    return dst


# --------------------------------------------------------------------------------------------
# per-step table
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class StepTable:
    """One row per recorded pre-impact state (= one decision), ordered by sim time."""

    step: np.ndarray            # global step index
    walk: np.ndarray
    walk_step: np.ndarray
    sim_time_ns: np.ndarray
    state: np.ndarray           # (K, 10) q1..q5 [rad], dq1..dq5 [rad/s]
    slope_rad: np.ndarray       # NaN where missing
    lookahead_rad: np.ndarray
    controller: np.ndarray      # 0 where missing
    mesh_index: np.ndarray      # -1 where missing
    distance: np.ndarray        # squared weighted mesh distance, NaN where missing
    far: np.ndarray
    latency_s: np.ndarray       # decision latency reported by the policy node
    fell: np.ndarray
    reason: list                # failure reason or ""
    receive_time_ns: np.ndarray  # recorder's log time of the state message (sim time in current bags)
    walks: list                 # per-walk statistics (dicts from biped/walk_stats)
    complete: bool
    errors: list                # error diagnostics recorded from the nodes
    invalid: dict = dataclasses.field(default_factory=dict)  # topic -> messages with values out of domain
    damage: list = dataclasses.field(default_factory=list)   # damaged regions of the file (RawRecording)
    foreign: dict = dataclasses.field(default_factory=dict)  # topic -> messages of other publishers
    provenance: str = ""
    custom_data: dict = dataclasses.field(default_factory=dict)  # metadata.yaml custom_data
    # lookahead of step g + 1 told at the state of g [rad] (terrain lookahead_steps 2); NaN where
    # one slope was told (and in recordings before StepSlope.next_lookahead)
    next_lookahead_rad: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.step.size)

    @property
    def steps(self) -> int:
        """Successful steps (decisions that did not fall)."""
        return int(np.count_nonzero(self.controller > 0) - np.count_nonzero(self.fell))

    @property
    def falls(self) -> int:
        """Rows whose step fell."""
        return int(np.count_nonzero(self.fell))

    def missing(self) -> dict:
        """Rows lacking each input (a complete run lacks nothing except, possibly, the last row)."""
        return {"slope": int(np.count_nonzero(np.isnan(self.slope_rad))),
                "lookahead": int(np.count_nonzero(np.isnan(self.lookahead_rad))),
                "choice": int(np.count_nonzero(self.controller == 0)),
                "mesh_distance": int(np.count_nonzero(np.isnan(self.distance)))}


def _stamp_ns(msg) -> int:
    return join_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)


def _kv(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def _as_int(v, allowed=None, minimum=None):
    """``v`` as an int if it is a finite whole number (in ``allowed`` / >= ``minimum``), else None.

    Recorded values come from the wire: a NaN, an infinity or 1e300 in a choice must not break
    the table (issue 12), it is an invalid value, counted as such.
    """
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or f != round(f) or abs(f) > 2**62:
        return None
    i = int(f)
    if allowed is not None and i not in allowed:
        return None
    if minimum is not None and i < minimum:
        return None
    return i


def _stat_int(d: dict, key: str, default=None, max_digits: int = 18):
    """An integer field of a walk_stats key/value list (strings on the wire) of at most
    ``max_digits`` digits, or ``default``."""
    v = d.get(key)
    if isinstance(v, str) and v.strip().lstrip("-").isdigit() and len(v.strip().lstrip("-")) <= max_digits:
        return int(v)
    return default


def step_table(rec: RawRecording) -> StepTable:
    """Join the messages of every step by header stamp into the per-step table.

    The state names its step (metastable_msgs/StepState; older recordings: biped/step_info or the
    frame_id); the slope, lookahead, choice, mesh distance, latency and fall of the same stamp fill
    its row, and slopes a stamped echo lacks come from /terrain/slopes_ahead by step index. Values
    outside their domain (a controller that is not 1 or 2, a negative mesh index, a state of the
    wrong size or with non-finite entries) leave the field missing and are counted per topic in
    ``invalid``; they never raise.

    Parameters
    ----------
    rec : RawRecording
        From :func:`read_recording`.

    Returns
    -------
    StepTable
        One row per pre-impact state, in sim-time order: indices, sim time [ns], state [rad, rad/s],
        slope and lookahead [rad], controller, mesh index, distance (eq. 15), far, latency [s],
        fall and reason; the walks' statistics, errors, invalid values, foreign messages.

    """
    states = rec.get(STATE_TOPIC)
    by = {}
    for topic in (SLOPE_TOPIC, LOOKAHEAD_TOPIC, CHOICE_TOPIC, DISTANCE_TOPIC, FALL_TOPIC):
        by[topic] = {_stamp_ns(m): m for _, m in rec.get(topic)}
    # recordings before metastable_msgs/StepState: the indices on biped/step_info (or, older,
    # in the state's frame_id), the state a sensor_msgs/JointState
    info = {_stamp_ns(m): (int(m.global_step), int(m.walk), int(m.walk_step))
            for _, m in rec.get(STEP_INFO_TOPIC)}
    rows = []
    seen = set()
    invalid: dict = {}
    for t_log, m in states:
        key = _stamp_ns(m)
        if key in seen:
            continue
        seen.add(key)
        if hasattr(m, "global_step"):  # metastable_msgs/StepState names its step
            g, w, k = int(m.global_step), int(m.walk), int(m.walk_step)
        elif key in info:  # biped/step_info named the step of this stamp
            g, w, k = info[key]
        else:  # recordings before step_info carried the step id in the state's frame_id
            try:
                g, w, k = parse_step_id(m.header.frame_id)
            except ValueError:
                g, w, k = -1, -1, -1
        x = np.concatenate([np.asarray(m.position, dtype=float), np.asarray(m.velocity, dtype=float)])
        if x.size != STATE_DIM or not np.all(np.isfinite(x)):
            invalid[STATE_TOPIC] = invalid.get(STATE_TOPIC, 0) + 1
            x = np.full(STATE_DIM, np.nan)
        rows.append((key, g, w, k, x, t_log))
    rows.sort(key=lambda r: r[0])
    n = len(rows)
    nan = np.full(n, np.nan)
    tab = StepTable(
        step=np.array([r[1] for r in rows], dtype=np.int64),
        walk=np.array([r[2] for r in rows], dtype=np.int64),
        walk_step=np.array([r[3] for r in rows], dtype=np.int64),
        sim_time_ns=np.array([r[0] for r in rows], dtype=np.int64),
        state=np.array([r[4] for r in rows], dtype=float).reshape(n, STATE_DIM),
        slope_rad=nan.copy(), lookahead_rad=nan.copy(),
        controller=np.zeros(n, dtype=np.int8), mesh_index=np.full(n, -1, dtype=np.int64),
        distance=nan.copy(), far=np.zeros(n, dtype=bool), latency_s=nan.copy(),
        fell=np.zeros(n, dtype=bool), reason=[""] * n,
        receive_time_ns=np.array([r[5] for r in rows], dtype=np.int64),
        walks=[], complete=rec.complete, errors=[], invalid=invalid, damage=list(rec.damage),
        foreign=rec.foreign(), provenance=rec.provenance, custom_data=dict(rec.custom_data),
        next_lookahead_rad=nan.copy())

    def bad(topic):
        invalid[topic] = invalid.get(topic, 0) + 1

    for i, r in enumerate(rows):
        key = r[0]
        if (m := by[SLOPE_TOPIC].get(key)) is not None:
            if hasattr(m, "lookahead"):  # metastable_msgs/StepSlope: both slopes of the step
                tab.slope_rad[i], tab.lookahead_rad[i] = m.slope, m.lookahead
                told = getattr(m, "next_lookahead", ())  # two slopes told (lookahead_steps 2)
                if len(told) == 1:
                    tab.next_lookahead_rad[i] = told[0]
            else:  # older recordings: geometry_msgs/Vector3Stamped, x = slope
                tab.slope_rad[i] = m.vector.x
        if (m := by[LOOKAHEAD_TOPIC].get(key)) is not None:
            tab.lookahead_rad[i] = m.vector.x
        if (m := by[CHOICE_TOPIC].get(key)) is not None:
            named = hasattr(m, "controller")  # metastable_msgs/PolicyChoice
            c = _as_int(m.controller if named else m.vector.x, allowed=(1, 2))
            j = _as_int(m.mesh_index if named else m.vector.y, minimum=-1)
            if c is None or j is None:
                bad(CHOICE_TOPIC)
            else:
                tab.controller[i] = c
                tab.mesh_index[i] = j
            if named:
                tab.distance[i] = m.mesh_distance
                tab.far[i] = bool(m.far)
                tab.latency_s[i] = m.decision_latency
        if (m := by[DISTANCE_TOPIC].get(key)) is not None:  # older recordings
            tab.distance[i] = m.vector.x
            tab.far[i] = m.vector.y > 0.5
            tab.latency_s[i] = m.vector.z
        if (m := by[FALL_TOPIC].get(key)) is not None:
            tab.fell[i] = True
            tab.reason[i] = m.status[0].message if m.status else "fall"
    # with slopes ahead the loop used the announced values: a step whose stamped echo was not
    # recorded (the terrain stopped first) takes its slope from /terrain/slopes_ahead, by index
    ahead_s, ahead_l, ahead_told = {}, {}, 1
    for _, m in rec.get(SLOPES_AHEAD_TOPIC):
        ahead_told = max(ahead_told, int(getattr(m, "lookahead_steps", 1)))
        for i, (sl, la) in enumerate(zip(m.slope, m.lookahead)):
            ahead_s.setdefault(int(m.first_step) + i, float(sl))
            ahead_l.setdefault(int(m.first_step) + i, float(la))
    if ahead_s:
        for i in range(n):
            g = int(tab.step[i])
            if np.isnan(tab.slope_rad[i]) and g in ahead_s:
                tab.slope_rad[i] = ahead_s[g]
            if np.isnan(tab.lookahead_rad[i]) and g in ahead_l:
                tab.lookahead_rad[i] = ahead_l[g]
            if ahead_told >= 2 and np.isnan(tab.next_lookahead_rad[i]) and g + 1 in ahead_l:
                tab.next_lookahead_rad[i] = ahead_l[g + 1]
    for _, m in rec.get(STATS_TOPIC):
        for st in m.status:
            tab.walks.append(_kv(st) | {"message": st.message})
    for _, m in rec.get(DIAGNOSTICS_TOPIC):
        for st in m.status:
            if st.level >= 2:
                tab.errors.append(f"{st.name}: {st.message}")
    return tab


def load_step_table(path) -> StepTable:
    """Read a recording's step-loop topics and join them into the per-step table.

    Parameters
    ----------
    path : path
        A bag directory or its .mcap file (complete, cut by a killed recorder, or damaged).

    Returns
    -------
    StepTable
        One row per pre-impact state: step indices, sim time [ns], state [rad, rad/s], slope and
        lookahead [rad], choice, mesh index and distance, decision latency [s], fall and reason.

    Raises
    ------
    RecordingError
        The path is not a readable recording.

    """
    return step_table(read_recording(path, STEP_TABLE_TOPICS))


def summary(tab: StepTable) -> dict:
    """Return the totals of a walk recording (what the runner prints and writes to summary.json).

    Parameters
    ----------
    tab : StepTable

    Returns
    -------
    dict
        Decisions, steps, falls, walks, wall and sim time [s], steps per second (wall receive
        times of the first and last decided state), controller usage, decision latency mean/p50/p99
        [ms], far-from-mesh count, fall reasons, missing and invalid values, foreign messages.

    """
    n = len(tab)
    decided = tab.controller > 0
    lat = tab.latency_s[~np.isnan(tab.latency_s)]
    recv = tab.receive_time_ns[decided]  # states nobody decided on (rejected input) do not count
    nd = int(recv.size)
    wall = (int(recv.max()) - int(recv.min())) * 1e-9 if nd > 1 else 0.0
    cd = {k: str(v) for k, v in tab.custom_data.items()}
    # wall-clock nanoseconds have 19 digits: read them with room for that, still bounded
    w_n, w_first, w_last = (_stat_int(cd, k, max_digits=20)
                            for k in ("wall_states", "wall_first_state_ns", "wall_last_state_ns"))
    if None not in (w_n, w_first, w_last):  # sim-time log times: the recorder notes the wall receive times
        nd = w_n
        wall = (w_last - w_first) * 1e-9 if nd > 1 else 0.0
    done = [w for w in tab.walks if w.get("done") == "true" and _stat_int(w, "walks") is not None]
    return {
        "decisions": int(np.count_nonzero(decided)),
        "steps": tab.steps,
        "falls": tab.falls,
        "walks": _stat_int(done[-1], "walks") if done else (int(tab.walk.max()) + 1 if n else 0),
        "sim_time_s": float(tab.sim_time_ns[decided].max() * 1e-9) if nd else 0.0,
        "wall_time_s": float(wall),
        "steps_per_s": float((nd - 1) / wall) if wall > 0 else float("nan"),
        "controller_usage": {str(c): int(np.count_nonzero(tab.controller == c)) for c in (1, 2)},
        "decision_latency_mean_ms": float(lat.mean() * 1e3) if lat.size else float("nan"),
        "decision_latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else float("nan"),
        "decision_latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else float("nan"),
        "far_from_mesh": int(np.count_nonzero(tab.far)),
        "fall_reasons": {r: tab.reason.count(r) for r in sorted(set(tab.reason)) if r},
        "complete_recording": bool(tab.complete),
        "missing": tab.missing(),
        "node_errors": len(tab.errors),
        "invalid_values": dict(sorted(tab.invalid.items())),
        "damaged_regions": len(tab.damage),
        "foreign_messages": dict(tab.foreign),
        "provenance": tab.provenance or "unknown",
    }


def format_table(tab: StepTable, limit: int | None = None) -> str:
    """Return the per-step table as text (angles in degrees for people; q in rad on the wire).

    Parameters
    ----------
    tab : StepTable
    limit : int, optional
        At most this many rows (first and last halves), default all.

    """
    head = (f"{'step':>6} {'walk':>4} {'k':>5} {'sim_t[s]':>10} {'slope':>6} {'look':>6} {'ctl':>3} "
            f"{'mesh':>6} {'dist':>9} " + " ".join(f"{n:>7}" for n in ("q1", "q2", "q3", "q4", "q5"))
            + "  fall")
    lines = [head, "-" * len(head)]
    idx = range(len(tab)) if limit is None or len(tab) <= limit else \
        list(range(limit // 2)) + [None] + list(range(len(tab) - limit // 2, len(tab)))
    for i in idx:
        if i is None:
            lines.append(f"{'...':>6}")
            continue
        q = np.degrees(tab.state[i, :5])
        sl = math.degrees(tab.slope_rad[i]) if not np.isnan(tab.slope_rad[i]) else float("nan")
        la = math.degrees(tab.lookahead_rad[i]) if not np.isnan(tab.lookahead_rad[i]) else float("nan")
        lines.append(f"{tab.step[i]:>6} {tab.walk[i]:>4} {tab.walk_step[i]:>5} {tab.sim_time_ns[i] * 1e-9:>10.4f} "
                     f"{sl:>6.2f} {la:>6.2f} {tab.controller[i]:>3} {tab.mesh_index[i]:>6} "
                     f"{tab.distance[i]:>9.3g} " + " ".join(f"{v:>7.2f}" for v in q)
                     + ("  " + tab.reason[i] if tab.fell[i] else ""))
    return "\n".join(lines)


CSV_COLUMNS = (("step", "walk", "walk_step", "sim_time_ns")
               + tuple(f"q{i}" for i in range(1, 6)) + tuple(f"dq{i}" for i in range(1, 6))
               + ("slope_rad", "lookahead_rad", "controller", "mesh_index", "mesh_distance", "far",
                  "latency_s", "fell", "reason", "next_lookahead_rad"))
"""Columns of :func:`write_csv`: indices, sim time [ns], state [rad, rad/s], slopes [rad], choice,
and the next step's lookahead told with two slopes per state [rad] (NaN otherwise)."""


def csv_rows(tab: StepTable) -> list:
    """The per-step table as rows of :data:`CSV_COLUMNS` (floats exact: written with repr)."""
    rows = []
    for i in range(len(tab)):
        rows.append([int(tab.step[i]), int(tab.walk[i]), int(tab.walk_step[i]), int(tab.sim_time_ns[i]),
                     *(float(v) for v in tab.state[i]), float(tab.slope_rad[i]), float(tab.lookahead_rad[i]),
                     int(tab.controller[i]), int(tab.mesh_index[i]), float(tab.distance[i]), int(bool(tab.far[i])),
                     float(tab.latency_s[i]), int(bool(tab.fell[i])), tab.reason[i],
                     float(tab.next_lookahead_rad[i])])
    return rows


def write_csv(tab: StepTable, path) -> Path:
    """Write the per-step table as CSV (header row, one row per pre-impact state).

    Floats are written exactly (``repr``); columns :data:`CSV_COLUMNS` with their units.

    Parameters
    ----------
    tab : StepTable
    path : path
        File to write.

    Returns
    -------
    pathlib.Path

    """
    import csv
    import io

    from metastable.io.safeio import atomic_write_text

    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for r in csv_rows(tab):
        w.writerow([repr(v) if isinstance(v, float) else v for v in r])
    return atomic_write_text(path, buf.getvalue())  # a full disk leaves no half CSV


def plot_table(tab: StepTable, out_png, title: str | None = None) -> Path:
    """Draw the walk to a PNG: joint angles, slope (true and lookahead), controller, over steps.

    Parameters
    ----------
    tab : StepTable
    out_png : path
        File to write.
    title : str, optional

    Returns
    -------
    pathlib.Path

    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(tab))
    fig, ax = plt.subplots(3, 1, figsize=(11, 8), sharex=True, gridspec_kw=dict(height_ratios=[3, 1.4, 1]))
    names = ("q1 stance hip", "q2 swing hip", "q3 stance knee", "q4 swing knee", "q5 torso")
    for j in range(5):
        ax[0].plot(x, np.degrees(tab.state[:, j]), lw=0.9, label=names[j])
    ax[0].set_ylabel("pre-impact angle [deg]")
    ax[0].legend(loc="upper right", fontsize=8, ncol=5)
    ax[1].step(x, np.degrees(tab.slope_rad), where="post", lw=0.9, label="true slope")
    if not np.allclose(tab.slope_rad, tab.lookahead_rad, equal_nan=True):
        ax[1].plot(x, np.degrees(tab.lookahead_rad), ".", ms=2, label="lookahead")
    ax[1].set_ylabel("slope [deg]")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(x, tab.controller, "|", ms=6, color="k", alpha=0.6)
    ax[2].set_yticks([1, 2])
    ax[2].set_ylim(0.5, 2.5)
    ax[2].set_ylabel("controller")
    if len(tab) > 1:  # share of zeta_2 over a sliding window: readable when the choice alternates
        w = max(5, min(50, len(tab) // 20))
        share = np.convolve((tab.controller == 2).astype(float), np.ones(w) / w, mode="same")
        tw = ax[2].twinx()
        tw.plot(x, share, color="tab:red", lw=1.0)
        tw.set_ylim(-0.05, 1.05)
        tw.set_ylabel(f"share of 2 ({w} steps)", color="tab:red", fontsize=8)
    ax[2].set_xlabel("decision (pre-impact state) index")
    for a in ax:
        for i in np.flatnonzero(tab.fell):
            a.axvline(i, color="r", lw=0.8, alpha=0.6)
    s = summary(tab)
    fig.suptitle(title or f"{len(tab)} decisions, {s['steps']} steps, {s['falls']} falls (red lines)")
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
