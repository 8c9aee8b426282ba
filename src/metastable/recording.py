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

Command line: :func:`inspect_main` (``metastable inspect RECORDING [--plot out.png]``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from .online import STATE_DIM, join_ns, parse_step_id

STATE_TOPIC = "/biped/pre_impact_state"
STEP_INFO_TOPIC = "/biped/step_info"
SLOPES_AHEAD_TOPIC = "/terrain/slopes_ahead"
SLOPE_TOPIC = "/terrain/slope"
LOOKAHEAD_TOPIC = "/terrain/lookahead"
CHOICE_TOPIC = "/policy/choice"
DISTANCE_TOPIC = "/policy/mesh_distance"
FALL_TOPIC = "/biped/fall"
STATS_TOPIC = "/biped/walk_stats"
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"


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
        cands = [t for t in self.msgtypes if t.endswith(name)]
        return cands[0] if len(cands) == 1 else name

    def get(self, name: str) -> list:
        """Messages of a loop topic (root-namespace name, see :meth:`topic`)."""
        return self.messages.get(self.topic(name), [])

    def count(self, name: str) -> int:
        return len(self.get(name))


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
    return topics is None or any(topic == t or topic.endswith(t) for t in topics)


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


def _read_stream(path: Path, topics=None) -> RawRecording:
    """Record-by-record read of an .mcap without (or with) summary, stopping at a truncated tail."""
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    f = _mcap_file(path)
    schemas, channels, msgs = {}, {}, []
    with open(f, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    msgs.append(rec)
                elif isinstance(rec, Chunk):  # pragma: no cover - records are expanded by default
                    pass
        except Exception:  # noqa: BLE001 - a truncated record ends the readable part
            pass
    typestore = get_typestore(Stores.EMPTY)
    types, defs = {}, {}
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        if sc is None:
            continue
        text = sc.data.decode()
        types[ch.topic] = sc.name
        defs[sc.name] = (sc.encoding, text)
    regs = {}
    for name, (enc, text) in defs.items():
        if enc != "ros2msg":
            raise RecordingError(f"{f}: schema encoding {enc!r} of {name} is not supported")
        regs.update(get_types_from_msg(text, name))
    typestore.register(regs)
    out = {}
    for m in msgs:
        ch = channels.get(m.channel_id)
        if ch is None or ch.topic not in types or not _wanted(ch.topic, topics):
            continue
        out.setdefault(ch.topic, []).append((m.log_time, typestore.deserialize_cdr(m.data, types[ch.topic])))
    for v in out.values():
        v.sort(key=lambda tm: tm[0])
    return RawRecording(Path(path), out, False, types, defs, _custom_data(Path(path)))


def resolve_recording(path) -> Path:
    """A bag directory, an .mcap file, or a run folder of metastable-walk (holding ``bag/``)."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"recording {p} does not exist")
    if p.is_dir() and not any(p.glob("*.mcap")) and (p / "bag").is_dir():
        return p / "bag"
    return p


def read_recording(path, topics=None) -> RawRecording:
    """Read every message of a recording (complete bag, or one whose recorder was killed), or
    only those of ``topics`` (names in the root namespace)."""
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

    ``out`` defaults to ``<path>-recovered``. Messages keep their log times and wire bytes.
    """
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    src = resolve_recording(path)
    f = _mcap_file(src)
    dst = Path(out) if out is not None else src.with_name(src.name.removesuffix(".mcap") + "-recovered")
    schemas, channels, msgs = {}, {}, []
    with open(f, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    msgs.append(rec)
        except Exception:  # noqa: BLE001 - truncated tail
            pass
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
    custom_data: dict = dataclasses.field(default_factory=dict)  # metadata.yaml custom_data

    def __len__(self) -> int:
        return int(self.step.size)

    @property
    def steps(self) -> int:
        """Successful steps (decisions that did not fall)."""
        return int(np.count_nonzero(self.controller > 0) - np.count_nonzero(self.fell))

    @property
    def falls(self) -> int:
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


def step_table(rec: RawRecording) -> StepTable:
    """Join the messages of every step by header stamp."""
    states = rec.get(STATE_TOPIC)
    by = {}
    for topic in (SLOPE_TOPIC, LOOKAHEAD_TOPIC, CHOICE_TOPIC, DISTANCE_TOPIC, FALL_TOPIC):
        by[topic] = {_stamp_ns(m): m for _, m in rec.get(topic)}
    info = {_stamp_ns(m): (int(m.global_step), int(m.walk), int(m.walk_step)) for _, m in rec.get(STEP_INFO_TOPIC)}
    rows = []
    seen = set()
    for t_log, m in states:
        key = _stamp_ns(m)
        if key in seen:
            continue
        seen.add(key)
        if key in info:  # biped/step_info names the step of this stamp
            g, w, k = info[key]
        else:  # recordings before step_info carried the step id in the state's frame_id
            try:
                g, w, k = parse_step_id(m.header.frame_id)
            except ValueError:
                g, w, k = -1, -1, -1
        x = np.concatenate([np.asarray(m.position, dtype=float), np.asarray(m.velocity, dtype=float)])
        if x.size != STATE_DIM:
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
        walks=[], complete=rec.complete, errors=[], custom_data=dict(rec.custom_data))
    for i, r in enumerate(rows):
        key = r[0]
        if (m := by[SLOPE_TOPIC].get(key)) is not None:
            tab.slope_rad[i] = m.vector.x
        if (m := by[LOOKAHEAD_TOPIC].get(key)) is not None:
            tab.lookahead_rad[i] = m.vector.x
        if (m := by[CHOICE_TOPIC].get(key)) is not None:
            tab.controller[i] = int(round(m.vector.x))
            tab.mesh_index[i] = int(round(m.vector.y))
        if (m := by[DISTANCE_TOPIC].get(key)) is not None:
            tab.distance[i] = m.vector.x
            tab.far[i] = m.vector.y > 0.5
            tab.latency_s[i] = m.vector.z
        if (m := by[FALL_TOPIC].get(key)) is not None:
            tab.fell[i] = True
            tab.reason[i] = m.status[0].message if m.status else "fall"
    # with slopes ahead the loop used the announced values: a step whose stamped echo was not
    # recorded (the terrain stopped first) takes its slope from /terrain/slopes_ahead, by index
    ahead_s, ahead_l = {}, {}
    for _, m in rec.get(SLOPES_AHEAD_TOPIC):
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
    for _, m in rec.get(STATS_TOPIC):
        for st in m.status:
            tab.walks.append(_kv(st) | {"message": st.message})
    for _, m in rec.get(DIAGNOSTICS_TOPIC):
        for st in m.status:
            if st.level >= 2:
                tab.errors.append(f"{st.name}: {st.message}")
    return tab


def load_step_table(path) -> StepTable:
    return step_table(read_recording(path, STEP_TABLE_TOPICS))


def summary(tab: StepTable) -> dict:
    """Totals of a walk recording (what the runner prints)."""
    n = len(tab)
    decided = tab.controller > 0
    lat = tab.latency_s[~np.isnan(tab.latency_s)]
    recv = tab.receive_time_ns[decided]  # states nobody decided on (rejected input) do not count
    nd = int(recv.size)
    wall = (int(recv.max()) - int(recv.min())) * 1e-9 if nd > 1 else 0.0
    cd = tab.custom_data
    if "wall_first_state_ns" in cd:  # sim-time log times: the recorder notes the wall receive times
        nd = int(cd["wall_states"])
        wall = (int(cd["wall_last_state_ns"]) - int(cd["wall_first_state_ns"])) * 1e-9 if nd > 1 else 0.0
    done = [w for w in tab.walks if w.get("done") == "true"]
    return {
        "decisions": int(np.count_nonzero(decided)),
        "steps": tab.steps,
        "falls": tab.falls,
        "walks": int(done[-1]["walks"]) if done else (int(tab.walk.max()) + 1 if n else 0),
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
    }


def format_table(tab: StepTable, limit: int | None = None) -> str:
    """The per-step table as text (angles in degrees for people; q in rad on the wire)."""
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
                  "latency_s", "fell", "reason"))
"""Columns of :func:`write_csv`: indices, sim time [ns], state [rad, rad/s], slopes [rad], choice."""


def csv_rows(tab: StepTable) -> list:
    """The per-step table as rows of :data:`CSV_COLUMNS` (floats exact: written with repr)."""
    rows = []
    for i in range(len(tab)):
        rows.append([int(tab.step[i]), int(tab.walk[i]), int(tab.walk_step[i]), int(tab.sim_time_ns[i]),
                     *(float(v) for v in tab.state[i]), float(tab.slope_rad[i]), float(tab.lookahead_rad[i]),
                     int(tab.controller[i]), int(tab.mesh_index[i]), float(tab.distance[i]), int(bool(tab.far[i])),
                     float(tab.latency_s[i]), int(bool(tab.fell[i])), tab.reason[i]])
    return rows


def write_csv(tab: StepTable, path) -> Path:
    """Write the per-step table as CSV (header row, one row per pre-impact state)."""
    import csv
    out = Path(path)
    with open(out, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in csv_rows(tab):
            w.writerow([repr(v) if isinstance(v, float) else v for v in r])
    return out


def plot_table(tab: StepTable, out_png, title: str | None = None) -> Path:
    """PNG of the walk: joint angles, slope (true and lookahead), controller, over steps."""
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


def inspect_main(argv=None) -> int:
    """``metastable inspect RECORDING [--plot out.png] [--limit N] [--all] [--json] [--recover]``."""
    ap = argparse.ArgumentParser(prog="metastable inspect",
                                 description="Print the per-step table of a walk recording (and plot it).")
    ap.add_argument("recording", help="bag directory (metadata.yaml + .mcap), .mcap file, or a metastable-walk run folder")
    ap.add_argument("--plot", metavar="PNG", help="render joint angles, slope and controller over steps")
    ap.add_argument("--limit", type=int, default=40, help="rows shown (first and last half; default 40)")
    ap.add_argument("--all", action="store_true", help="show every row")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON instead of the table")
    ap.add_argument("--csv", metavar="FILE", help="write the per-step table as CSV (columns: recording.CSV_COLUMNS)")
    ap.add_argument("--recover", metavar="OUT", nargs="?", const="",
                    help="rewrite an incomplete recording as a complete bag (default <recording>-recovered)")
    a = ap.parse_args(argv)
    try:
        if a.recover is not None:
            dst = recover_recording(a.recording, a.recover or None)
            print(f"recovered bag written to {dst}")
        tab = load_step_table(a.recording)
    except RecordingError as exc:
        print(f"metastable inspect: {exc}", file=sys.stderr)
        return 2
    s = summary(tab)
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        print(format_table(tab, None if a.all else a.limit))
        print()
        if not tab.complete:
            print("note: the recording is incomplete (recorder stopped without closing it); "
                  "every complete chunk was read. Use --recover to rewrite it.")
        print(" ".join(f"{k}={v}" for k, v in s.items() if k not in ("missing",)))
    if a.plot:
        print(f"plot written to {plot_table(tab, a.plot)}")
    if a.csv:
        print(f"{len(tab)} rows written to {write_csv(tab, a.csv)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(inspect_main())
