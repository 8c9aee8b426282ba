"""The viewer topics of a walk recording, read back and drawn: /robot_description, /tf, /tf_static,
/joint_states and /terrain/markers (no ROS needed).

What Foxglove's 3D panel does with a recording, as plain arrays: compose the TF tree into frame
positions in ``odom`` and draw the links of the URDF over the terrain markers
(:func:`render_frames`, headless matplotlib).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from metastable.online import join_ns, names
from metastable.io.recording import RecordingError, resolve_recording

DESCRIPTION_TOPIC = names.recorded(names.ROBOT_DESCRIPTION)
TF_TOPIC = names.recorded(names.TF)
TF_STATIC_TOPIC = names.recorded(names.TF_STATIC)
JOINT_STATES_TOPIC = names.recorded(names.JOINT_STATES)
MARKERS_TOPIC = names.recorded(names.MARKERS)
VIEWER_TOPICS = (DESCRIPTION_TOPIC, TF_TOPIC, TF_STATIC_TOPIC, JOINT_STATES_TOPIC, MARKERS_TOPIC)


def _stamp(h) -> int:
    return join_ns(h.stamp.sec, h.stamp.nanosec)


@dataclasses.dataclass
class Scene:
    """Viewer messages of a recording, by topic: lists of (log_time_ns, message), and the URDF."""

    urdf: str
    messages: dict

    def tf_samples(self) -> list:
        """[(stamp_ns, {child: (parent, translation (3,), quaternion (4,))})] of /tf, by stamp."""
        out = []
        for _, m in self.messages.get(TF_TOPIC, []):
            d = {}
            stamp = None
            for t in m.transforms:
                tr, q = t.transform.translation, t.transform.rotation
                d[t.child_frame_id] = (t.header.frame_id, np.array([tr.x, tr.y, tr.z]),
                                       np.array([q.x, q.y, q.z, q.w]))
                stamp = _stamp(t.header)
            out.append((stamp, d))
        return out

    def static(self) -> dict:
        """Return the static transforms of /tf_static: ``{child frame: (parent, translation [m], rotation quaternion)}``."""
        d = {}
        for _, m in self.messages.get(TF_STATIC_TOPIC, []):
            for t in m.transforms:
                tr, q = t.transform.translation, t.transform.rotation
                d[t.child_frame_id] = (t.header.frame_id, np.array([tr.x, tr.y, tr.z]),
                                       np.array([q.x, q.y, q.z, q.w]))
        return d

    def joint_states(self) -> dict:
        """stamp_ns -> (names, position, velocity, effort) of /joint_states."""
        return {_stamp(m.header): (list(m.name), np.asarray(m.position), np.asarray(m.velocity),
                                   np.asarray(m.effort)) for _, m in self.messages.get(JOINT_STATES_TOPIC, [])}


def read_scene(path, t_from_ns: int | None = None, t_to_ns: int | None = None) -> Scene:
    """Read the viewer topics of a recording (optionally only log times in [t_from, t_to]).

    Parameters
    ----------
    path : path
        Bag directory, .mcap or run folder.
    t_from_ns, t_to_ns : int, optional
        Log-time window [ns] (sim time).

    Returns
    -------
    Scene
        /robot_description, /tf, /tf_static, /joint_states and /terrain/markers messages.

    """
    from rosbags.highlevel import AnyReader

    p = resolve_recording(path)
    msgs = {}
    with AnyReader([p]) as reader:
        conns = [c for c in reader.connections if c.topic in VIEWER_TOPICS]
        if not any(c.topic == TF_TOPIC for c in conns):
            raise RecordingError(f"{p} has no /tf (recorded without motion?)")
        kw = {}
        if t_from_ns is not None:
            kw["start"] = int(t_from_ns)
        if t_to_ns is not None:
            kw["stop"] = int(t_to_ns) + 1
        static = [c for c in conns if c.topic in (DESCRIPTION_TOPIC, TF_STATIC_TOPIC)]
        for conn, t, raw in reader.messages(connections=static):
            msgs.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
        moving = [c for c in conns if c not in static]
        for conn, t, raw in reader.messages(connections=moving, **kw):
            msgs.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    urdf = msgs.get(DESCRIPTION_TOPIC, [(0, None)])[0][1]
    return Scene(urdf.data if urdf is not None else "", msgs)


def quaternion_matrix(q) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def compose(edges: dict, root: str = "odom") -> dict:
    """Return the poses in ``root`` of every frame reachable from it: frame -> (R (3, 3), p (3,) [m]).

    Parameters
    ----------
    edges : dict
        child -> (parent, translation [m], quaternion (x, y, z, w)), as in :meth:`Scene.tf_samples`.
    root : str
        The fixed frame.

    """
    out = {root: (np.eye(3), np.zeros(3))}
    pending = dict(edges)
    progress = True
    while pending and progress:
        progress = False
        for child, (parent, t, q) in list(pending.items()):
            if parent in out:
                R, p = out[parent]
                out[child] = (R @ quaternion_matrix(q), p + R @ np.asarray(t, dtype=float))
                del pending[child]
                progress = True
    return out


def torso_length(urdf: str) -> float:
    """Length of base_link's visual cylinder (the torso) [m]."""
    root = ET.fromstring(urdf)
    for ln in root.findall("link"):
        if ln.get("name") == "base_link":
            c = ln.find("visual/geometry/cylinder")
            if c is not None:
                return float(c.get("length"))
    return 0.0


def render_frames(path, out_png, times_s=None, n: int = 6, title: str | None = None) -> Path:
    """Draw the biped from the recorded /tf (+ /tf_static) and URDF over the terrain markers.

    One panel, the frames overlaid left to right (the biped walks in +x), world x-z plane.

    Parameters
    ----------
    path : path
        A recording with viewer topics.
    out_png : path
        File to write.
    times_s : sequence of float, optional
        Sim times [s] of the frames (the nearest /tf sample each); default ``n`` evenly spaced over
        the first walk's first few steps.
    n : int
        Number of frames without ``times_s``.
    title : str, optional

    Returns
    -------
    pathlib.Path

    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if times_s is None:
        times_s = np.linspace(0.0, 3.0, n)
    times_s = [float(t) for t in times_s]
    sc = read_scene(path, int((min(times_s) - 0.05) * 1e9) if min(times_s) > 0.05 else None,
                    int((max(times_s) + 0.05) * 1e9))
    samples = sc.tf_samples()
    if not samples:
        raise RecordingError(f"{path}: no /tf samples")
    stamps = np.array([s for s, _ in samples], dtype=np.int64)
    static = sc.static()
    L_torso = torso_length(sc.urdf)
    fig, ax = plt.subplots(figsize=(11, 4.2))
    last_markers = None
    t_max = int(max(times_s) * 1e9)
    for t_log, m in sc.messages.get(MARKERS_TOPIC, []):
        if t_log <= t_max:
            last_markers = m
    if last_markers is not None:
        for mk in last_markers.markers:
            pts = np.array([[p.x, p.z] for p in mk.points])
            if pts.size:
                ax.plot(pts[:, 0], pts[:, 1], "-", lw=2.5 if mk.ns == "ground_ahead" else 1.8,
                        color=(mk.color.r, mk.color.g, mk.color.b), label=mk.ns, zorder=1)
    cmap = plt.get_cmap("viridis")
    for i, ts in enumerate(times_s):
        j = int(np.argmin(np.abs(stamps - int(round(ts * 1e9)))))
        poses = compose({**static, **samples[j][1]}, "world")
        alpha = 0.35 + 0.65 * (i + 1) / len(times_s)
        col = cmap(i / max(1, len(times_s) - 1))

        def xz(frame):
            return poses[frame][1][[0, 2]]

        R, p = poses["base_link"]
        top = p + R @ np.array([0.0, 0.0, L_torso])
        ax.plot([p[0], top[0]], [p[2], top[2]], "-", lw=4, color=col, alpha=alpha, zorder=3)
        for leg, ls in (("left", "-"), ("right", "--")):
            chain = np.array([xz("base_link"), xz(f"{leg}_shin"), xz(f"{leg}_sole")])
            ax.plot(chain[:, 0], chain[:, 1], ls, lw=2.5, color=col, alpha=alpha, zorder=3,
                    label=f"{leg} leg" if i == 0 else None)
        ax.plot(*xz("base_link"), "o", color=col, ms=4, zorder=4)
        ax.text(top[0], top[2] + 0.05, f"{stamps[j] * 1e-9:.2f} s", ha="center", fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (world)")
    ax.set_ylabel("z [m]")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(title or f"{Path(str(path)).name}: frames from the recorded /tf and URDF "
                 "(solid = left leg, dashed = right leg)")
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
