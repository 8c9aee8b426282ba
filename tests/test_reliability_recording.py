"""Issue 12 (reliability) for recordings, without ROS: values that break the table, damage in the
middle of an .mcap, recovery that must not overwrite its source."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from metastable import online
from metastable.cli.recordings import inspect_main
from metastable.io import recording

pytest.importorskip("rosbags")
from test_recording import _write_bag  # noqa: E402


def _write_choices(path, values):
    """A bag of len(values) steps whose choice vector.x takes the given values."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    JS, V3S, V3, H, T = (ts.types[t] for t in ("sensor_msgs/msg/JointState", "geometry_msgs/msg/Vector3Stamped",
                                               "geometry_msgs/msg/Vector3", "std_msgs/msg/Header",
                                               "builtin_interfaces/msg/Time"))
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    cs = w.add_connection(recording.STATE_TOPIC, JS.__msgtype__, typestore=ts)
    cc = w.add_connection(recording.CHOICE_TOPIC, V3S.__msgtype__, typestore=ts)
    for g, v in enumerate(values):
        h = H(stamp=T(sec=g + 1, nanosec=0), frame_id=online.format_step_id(g, 0, g))
        w.write(cs, 10 * g, ts.serialize_cdr(JS(header=h, name=list(online.JOINT_NAMES), position=np.zeros(5),
                                                velocity=np.zeros(5), effort=np.zeros(0)), JS.__msgtype__))
        w.write(cc, 10 * g + 1, ts.serialize_cdr(V3S(header=h, vector=V3(x=v, y=v, z=0.0)), V3S.__msgtype__))
    w.close()


def test_nan_and_absurd_choices_are_invalid_values_not_a_crash(tmp_path, capsys):
    """Defect 1: a NaN on policy/choice made step_table raise (no summary, inspect failed)."""
    bag = tmp_path / "bag"
    _write_choices(bag, [1.0, math.nan, 2.0, math.inf, 1e300, 3.0, 1.5, 2.0])
    tab = recording.load_step_table(bag)
    assert tab.controller.tolist() == [1, 0, 2, 0, 0, 0, 0, 2]
    s = recording.summary(tab)
    assert s["decisions"] == 3 and s["invalid_values"] == {recording.CHOICE_TOPIC: 5}
    json.dumps(s)  # the summary stays serialisable
    assert inspect_main([str(bag), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["invalid_values"] == {recording.CHOICE_TOPIC: 5}


def _damage_middle(bag):
    """Overwrite 64 bytes in the middle of the data section; return the .mcap path."""
    f = next(bag.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 64] = b"\xa5" * 64
    f.write_bytes(bytes(data))
    return f, mid


def _many_chunk_bag(bag, n=300):
    BagWriter = pytest.importorskip("metastable_launch.recorder").BagWriter
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    V3S, V3, H, T = (ts.types[t] for t in ("geometry_msgs/msg/Vector3Stamped", "geometry_msgs/msg/Vector3",
                                           "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    w = BagWriter(bag, [(recording.SLOPE_TOPIC, "geometry_msgs/msg/Vector3Stamped", "step")])
    for g in range(n):
        h = H(stamp=T(sec=g, nanosec=0), frame_id=online.format_step_id(g, 0, g))
        w.write(recording.SLOPE_TOPIC, g, ts.serialize_cdr(V3S(header=h, vector=V3(x=0.0, y=0.0, z=0.0)),
                                                           V3S.__msgtype__))
        w.flush()  # one chunk per step, as the recorder writes them
    w.close()


def test_damage_in_the_middle_is_named_and_the_valid_chunks_after_it_are_kept(tmp_path, capsys):
    """Defect 8: reported with rc 0 as 'recorder stopped', and --recover dropped every later chunk."""
    bag = tmp_path / "bag"
    _many_chunk_bag(bag, 300)
    f, mid = _damage_middle(bag)
    raw = recording.read_recording(bag)
    n = raw.count(recording.SLOPE_TOPIC)
    assert 290 <= n < 300  # only the chunks the damage touched are lost
    stamps = [m.header.stamp.sec for _, m in raw.get(recording.SLOPE_TOPIC)]
    assert stamps[-1] == 299 and not raw.complete
    assert len(raw.damage) == 1 and "damaged bytes at offsets" in raw.damage[0]
    rc = inspect_main([str(bag), "--json"])
    out, err = capsys.readouterr()
    assert rc == 1 and "damaged recording" in err and err.count("\n") == 1
    assert "recorder stopped" not in out + err
    assert json.loads(out)["damaged_regions"] == 1
    fixed = recording.recover_recording(bag, tmp_path / "fixed")
    raw2 = recording.read_recording(fixed)
    assert raw2.complete and raw2.count(recording.SLOPE_TOPIC) == n and not raw2.damage


def test_a_killed_recorder_is_not_damage(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag, n=300, truncate=True)
    raw = recording.read_recording(bag)
    assert not raw.complete and raw.damage == []
    assert inspect_main([str(bag), "--limit", "4"]) == 0
    assert "recorder stopped without closing it" in capsys.readouterr().out


def test_recover_never_overwrites_its_source(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag, n=50, truncate=True)
    before = next(bag.glob("*.mcap")).read_bytes()
    rc = inspect_main([str(bag), "--recover", str(bag)])
    err = capsys.readouterr().err
    assert rc == 2 and "exists" in err and err.count("\n") == 1
    assert next(bag.glob("*.mcap")).read_bytes() == before
    rc = inspect_main([str(bag), "--recover", str(tmp_path / "no" / "where")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_plot_into_a_missing_folder_is_one_line(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag)
    rc = inspect_main([str(bag), "--plot", str(tmp_path / "missing" / "walk.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "does not exist" in err and err.count("\n") == 1


def test_garbage_files_are_one_error(tmp_path, capsys):
    for i, data in enumerate((b"", b"\x89MCAP0\r\n", b"\x89MCAP0\r\n" + b"\x06" * 100, bytes(range(256)) * 4)):
        f = tmp_path / f"g{i}.mcap"
        f.write_bytes(data)
        rc = inspect_main([str(f)])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, (i, err)
