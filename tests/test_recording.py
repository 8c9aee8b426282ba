"""metastable.io.recording without ROS: bags written with rosbags' Writer and CDR from its typestore."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from metastable import online
from metastable.cli.recordings import inspect_main
from metastable.io import recording

pytest.importorskip("rosbags")


def _write_bag(path, n=30, fall_at=(11,), truncate=False):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    JS = ts.types["sensor_msgs/msg/JointState"]
    V3S = ts.types["geometry_msgs/msg/Vector3Stamped"]
    V3 = ts.types["geometry_msgs/msg/Vector3"]
    H = ts.types["std_msgs/msg/Header"]
    T = ts.types["builtin_interfaces/msg/Time"]
    DA = ts.types["diagnostic_msgs/msg/DiagnosticArray"]
    DS = ts.types["diagnostic_msgs/msg/DiagnosticStatus"]
    KV = ts.types["diagnostic_msgs/msg/KeyValue"]
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    w.open()
    c = {t: w.add_connection(t, ty, typestore=ts) for t, ty in (
        (recording.STATE_TOPIC, JS.__msgtype__), (recording.SLOPE_TOPIC, V3S.__msgtype__),
        (recording.LOOKAHEAD_TOPIC, V3S.__msgtype__), (recording.CHOICE_TOPIC, V3S.__msgtype__),
        (recording.DISTANCE_TOPIC, V3S.__msgtype__), (recording.FALL_TOPIC, DA.__msgtype__),
        (recording.STATS_TOPIC, DA.__msgtype__))}
    walk, k, t_ns = 0, 0, 0
    for g in range(n):
        sec, ns = online.split_ns(t_ns)
        h = H(stamp=T(sec=sec, nanosec=ns), frame_id=online.format_step_id(g, walk, k))
        x = np.full(10, 0.01 * g)
        ser = ts.serialize_cdr
        # deliberately out of order: the choice before the state, the slope last
        w.write(c[recording.CHOICE_TOPIC], 10 * g + 1,
                ser(V3S(header=h, vector=V3(x=1.0 + (g % 2), y=float(g), z=40.0)), V3S.__msgtype__))
        w.write(c[recording.STATE_TOPIC], 10 * g + 2,
                ser(JS(header=h, name=list(online.JOINT_NAMES), position=x[:5], velocity=x[5:],
                       effort=np.zeros(0)), JS.__msgtype__))
        w.write(c[recording.LOOKAHEAD_TOPIC], 10 * g + 3,
                ser(V3S(header=h, vector=V3(x=math.radians(0.25 * g), y=0.0, z=0.0)), V3S.__msgtype__))
        w.write(c[recording.DISTANCE_TOPIC], 10 * g + 4,
                ser(V3S(header=h, vector=V3(x=1e-4 * g, y=float(g > 20), z=2e-4)), V3S.__msgtype__))
        w.write(c[recording.SLOPE_TOPIC], 10 * g + 5,
                ser(V3S(header=h, vector=V3(x=math.radians(0.25 * g), y=0.0, z=0.0)), V3S.__msgtype__))
        if g in fall_at:
            st = DS(level=2, name="biped_sim_node: fall", message="stance_slip", hardware_id="", values=[])
            w.write(c[recording.FALL_TOPIC], 10 * g + 6, ser(DA(header=h, status=[st]), DA.__msgtype__))
            st = DS(level=1, name="biped_sim_node: walk", message="walk fell", hardware_id="",
                    values=[KV(key="walk", value=str(walk)), KV(key="done", value="false")])
            w.write(c[recording.STATS_TOPIC], 10 * g + 7, ser(DA(header=h, status=[st]), DA.__msgtype__))
            walk, k = walk + 1, 0
        else:
            k += 1
        t_ns += 500_000_000 + g
    w.close()
    if truncate:  # what a SIGKILLed recorder leaves: no summary, no footer
        f = next(path.glob("*.mcap"))
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])


def test_step_table_joins_by_stamp(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag)
    raw = recording.read_recording(bag)
    assert raw.complete
    tab = recording.step_table(raw)
    assert len(tab) == 30 and tab.step.tolist() == list(range(30))
    assert tab.walk[11] == 0 and tab.walk[12] == 1 and tab.walk_step[12] == 0
    assert tab.controller.tolist() == [1 + (g % 2) for g in range(30)]
    assert tab.mesh_index.tolist() == list(range(30))
    assert np.array_equal(tab.slope_rad, [math.radians(0.25 * g) for g in range(30)])
    assert tab.fell.tolist() == [g == 11 for g in range(30)] and tab.reason[11] == "stance_slip"
    assert tab.far.sum() == 9 and np.allclose(tab.latency_s, 2e-4)
    assert np.array_equal(tab.state[7], np.full(10, 0.01 * 7))  # bit for bit
    s = recording.summary(tab)
    assert s["falls"] == 1 and s["steps"] == 29 and s["controller_usage"] == {"1": 15, "2": 15}
    assert s["missing"] == {"slope": 0, "lookahead": 0, "choice": 0, "mesh_distance": 0}
    text = recording.format_table(tab, limit=10)
    assert "stance_slip" not in text.splitlines()[-1] and "..." in text


def test_truncated_recording_is_read_and_recovered(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, n=400, truncate=True)
    raw = recording.read_recording(bag)
    assert not raw.complete and raw.count(recording.STATE_TOPIC) == 400  # one chunk, summary cut off
    fixed = recording.recover_recording(bag, tmp_path / "fixed")
    assert recording.read_recording(fixed).complete


def test_recording_cut_inside_the_data_keeps_every_complete_chunk(tmp_path):
    BagWriter = pytest.importorskip("metastable_launch.recorder").BagWriter
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    V3S, V3, H, T = (ts.types[t] for t in ("geometry_msgs/msg/Vector3Stamped", "geometry_msgs/msg/Vector3",
                                           "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    bag = tmp_path / "bag"
    w = BagWriter(bag, [(recording.SLOPE_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step")])
    sizes = []
    for g in range(400):
        h = H(stamp=T(sec=g, nanosec=0), frame_id=online.format_step_id(g, 0, g))
        w.write(recording.SLOPE_TOPIC, g, ts.serialize_cdr(V3S(header=h, vector=V3(x=0.0, y=0.0, z=0.0)),
                                                           V3S.__msgtype__))
        w.flush()  # the recorder does this at every new step
        sizes.append(next(bag.glob("*.mcap")).stat().st_size)
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: sizes[249] + 7])  # killed while writing step 250
    raw = recording.read_recording(bag)
    assert not raw.complete and raw.count(recording.SLOPE_TOPIC) == 250
    raw2 = recording.read_recording(recording.recover_recording(bag, tmp_path / "fixed"))
    assert raw2.complete and raw2.count(recording.SLOPE_TOPIC) == 250


def test_inspect_main_prints_and_plots(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag)
    png = tmp_path / "walk.png"
    assert inspect_main([str(bag), "--plot", str(png), "--limit", "6"]) == 0
    out = capsys.readouterr().out
    assert "decisions=30" in out and "falls=1" in out and png.stat().st_size > 10_000
    assert inspect_main([str(bag), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 29
    assert inspect_main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert inspect_main([str(tmp_path / "empty")]) == 2


def test_inspect_recover_option(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag, n=300, truncate=True)
    assert inspect_main([str(bag), "--recover", str(tmp_path / "rec"), "--json"]) == 0
    assert (tmp_path / "rec" / "metadata.yaml").is_file()
    shutil.rmtree(tmp_path / "rec")


def test_wall_clock_nanoseconds_of_19_digits_are_read():
    """The recorder notes wall receive times (19-digit ns) in custom_data; the summary's wall time
    and steps per second come from them, not from the sim-time log times."""
    from metastable.io.recording import _stat_int

    cd = {"wall_first_state_ns": "1765843852123456789", "wall_states": "300"}
    assert _stat_int(cd, "wall_first_state_ns", max_digits=20) == 1765843852123456789
    assert _stat_int(cd, "wall_first_state_ns") is None          # walk_stats fields stay bounded
    assert _stat_int({"x": "1" * 25}, "x", max_digits=20) is None


# StepSlope and SlopesAhead as recorded before the two-step lookahead (issue G part 2) added
# next_lookahead and lookahead_steps; such bags carry these schemas and must still read
OLD_STEP_SLOPE = """std_msgs/Header header
uint64 global_step
float64 slope
float64 lookahead
"""
OLD_SLOPES_AHEAD = """std_msgs/Header header
uint64 first_step
float64[] slope
float64[] lookahead
"""


def _write_step_bag(path, slope_def: str, ahead_def: str, n=12):
    """A bag of StepState and StepSlope (+ SlopesAhead) messages with the given definitions."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from metastable_launch import msgdefs

    ts = get_typestore(Stores.ROS2_JAZZY)
    state_def = msgdefs.msgdef("metastable_msgs/msg/StepState").split("\n" + "=" * 80 + "\n")[0]
    types = {}
    for name, text in (("StepState", state_def), ("StepSlope", slope_def), ("SlopesAhead", ahead_def)):
        types.update(get_types_from_msg(text, f"metastable_msgs/msg/{name}"))
    ts.register(types)
    St, Sl, Ah = (ts.types[f"metastable_msgs/msg/{n}"] for n in ("StepState", "StepSlope", "SlopesAhead"))
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    new = "next_lookahead" in slope_def
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    c = {t: w.add_connection(t, ty.__msgtype__, typestore=ts) for t, ty in (
        (recording.STATE_TOPIC, St), (recording.SLOPE_TOPIC, Sl), ("/terrain/slopes_ahead", Ah))}
    la = [math.radians(0.25 * (g % 7)) for g in range(n + 1)]
    extra = {"lookahead_steps": 2} if new else {}
    w.write(c["/terrain/slopes_ahead"], 1, ts.serialize_cdr(
        Ah(header=H(stamp=T(sec=0, nanosec=0), frame_id="world"), first_step=0,
           slope=np.array(la), lookahead=np.array(la), **extra), Ah.__msgtype__))
    for g in range(n):
        h = H(stamp=T(sec=g + 1, nanosec=0), frame_id="base_link")
        x = np.full(5, 0.01 * g)
        w.write(c[recording.STATE_TOPIC], 10 * g + 2, ts.serialize_cdr(
            St(header=h, global_step=g, walk=0, walk_step=g, position=x, velocity=-x), St.__msgtype__))
        extra = {"next_lookahead": np.array([la[g + 1]])} if new else {}
        w.write(c[recording.SLOPE_TOPIC], 10 * g + 3, ts.serialize_cdr(
            Sl(header=h, global_step=g, slope=la[g], lookahead=la[g], **extra), Sl.__msgtype__))
    w.close()
    return la


@pytest.mark.parametrize("era", ["before two-step", "now"])
def test_step_slopes_of_either_definition_read(tmp_path, era):
    from metastable_launch import msgdefs  # the current definitions: the venv's share/*.msg

    if era == "now":
        defs = [msgdefs.msgdef(f"metastable_msgs/msg/{n}").split("\n" + "=" * 80 + "\n")[0]
                for n in ("StepSlope", "SlopesAhead")]
        assert "float64[] next_lookahead" in defs[0] and "uint8 lookahead_steps" in defs[1]
    else:
        defs = [OLD_STEP_SLOPE, OLD_SLOPES_AHEAD]
    la = _write_step_bag(tmp_path / "bag", *defs)
    raw = recording.read_recording(tmp_path / "bag")  # rosbags: schemas against their RIHS01 hashes
    tab = recording.step_table(raw)
    assert tab.step.tolist() == list(range(12))
    assert tab.lookahead_rad.tolist() == la[:12] and tab.slope_rad.tolist() == la[:12]
    slopes = [m for _, m in raw.get(recording.SLOPE_TOPIC)]
    ahead = [m for _, m in raw.get("/terrain/slopes_ahead")]
    if era == "now":
        assert [list(m.next_lookahead) for m in slopes] == [[v] for v in la[1:13]]
        assert ahead[0].lookahead_steps == 2
        assert tab.next_lookahead_rad.tolist() == la[1:13]
    else:
        assert not hasattr(slopes[0], "next_lookahead") and not hasattr(ahead[0], "lookahead_steps")
        assert np.isnan(tab.next_lookahead_rad).all()
    csv = tmp_path / "steps.csv"
    recording.write_csv(tab, csv)
    head, first = csv.read_text().splitlines()[:2]
    assert head.split(",")[-1] == "next_lookahead_rad"
    assert first.split(",")[-1] == (repr(la[1]) if era == "now" else "nan")
