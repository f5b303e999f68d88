"""torchprim.data.formats: every format round trips exactly, every bad file is named in its error,
writes are atomic and never clobber a file unless asked."""

import os
import re
import sys
import types

import numpy as np
import pytest
import scipy.io
import torch

from torchprim.data import formats
from torchprim.data.demonstrations import Demonstrations
from torchprim.data.formats import (DroppedRowsWarning, from_sim_dataset, load, read_csv, read_csv_folder,
                                    read_lasa_mat, save, write_csv_folder)
from torchprim.sim.recording import Recorder

CHANNELS = ["q0", "q1", "fx", "f(t)", "m [1]"]  # "f(t)" and "m [1]" look like units and must not become them
UNITS = {"q0": "rad", "q1": "rad", "fx": "N", "f(t)": "N m", "m [1]": ""}


def make_demos(rng, dtype=torch.float64, lengths=(30, 45, 12)):
    """Three demos of different lengths, uneven ROS-size stamps, values over many decades."""
    values, times, meta = [], [], []
    for i, n in enumerate(lengths):
        times.append(torch.as_tensor(1.7e9 + np.cumsum(rng.uniform(0.005, 0.02, n))))
        scale = np.array([1.0, 10.0, 1e-3, 1e5, 1e-12])
        values.append(torch.as_tensor(rng.standard_normal((n, 5)) * scale, dtype=dtype))
        meta.append({"subject": f"s{i}", "trial": i, "gain": 0.5 * i + 0.1, "tags": ["a", "b"], "nested": {"k": [1, 2]}})
    return Demonstrations(values, times, channels=CHANNELS, units=UNITS, metadata=meta)


def assert_same(a, b, *, metadata=True, values_dtype=None):
    assert len(a) == len(b)
    assert a.channels == b.channels
    assert a.units == b.units
    for (ta, va, ma), (tb, vb, mb) in zip(a, b):
        assert tb.dtype == torch.float64 and torch.equal(ta, tb)
        assert vb.dtype == (values_dtype or va.dtype)
        assert torch.equal(va.to(vb.dtype), vb)
        if metadata:
            assert {k: v for k, v in ma.items() if k != "source"} == {k: v for k, v in mb.items() if k != "source"}


def raises_naming(path, pattern, fn, *args, **kwargs):
    """``fn`` raises a ValueError whose message names ``path`` and matches ``pattern``."""
    with pytest.raises(ValueError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert re.search(pattern, msg), msg
    return msg


def write(path, text):
    path.write_text(text, encoding="utf-8", newline="")
    return path


# ------------------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("suffix", [".npz", ".pt"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_npz_and_pt_round_trip_everything(tmp_path, rng, suffix, dtype):
    d = make_demos(rng, dtype)
    p = save(d, tmp_path / f"demos{suffix}")
    back = load(p)
    assert_same(d, back)  # float32 stays float32
    assert all(m["source"] == str(p) for m in back.metadata)
    assert_same(d.select("q*"), load(p, channels=["q*"]))


def test_long_csv_round_trips_values_times_channels_units(tmp_path, rng):
    d = make_demos(rng)
    p = save(d, tmp_path / "demos.csv")
    text = p.read_text()
    assert text.splitlines()[0] == "demo,t,q0 [rad],q1 [rad],fx [N],f(t) [N m],m [1] []"
    back = load(p)
    assert_same(d, back, metadata=False)  # shortest-repr cells read back to the same float64
    assert [m["demo"] for m in back.metadata] == [0, 1, 2]
    assert all(m["source"] == str(p) for m in back.metadata)
    # float32 values are written with 9 digits: exact once read back as float32
    d32 = make_demos(np.random.default_rng(5), torch.float32)
    p32 = save(d32, tmp_path / "demos32.csv")
    assert_same(d32, load(p32, dtype=torch.float32), metadata=False)


def test_csv_folder_round_trip(tmp_path, rng):
    d = make_demos(rng)
    folder = save(d, tmp_path / "recordings")  # no suffix: a folder of CSVs
    assert sorted(os.listdir(folder)) == ["demo_000.csv", "demo_001.csv", "demo_002.csv"]
    assert (folder / "demo_000.csv").read_text().startswith("t,q0 [rad],")
    back = load(folder)
    assert_same(d, back, metadata=False)
    assert [m["source"] for m in back.metadata] == [str(folder / f"demo_00{i}.csv") for i in range(3)]


def test_long_csv_keeps_string_demo_ids(tmp_path, rng):
    meta = [{"demo": "subject 1, trial 2"}, {"demo": 'the "good" one'}]
    values = [torch.zeros(3, 1, dtype=torch.float64), torch.ones(4, 1, dtype=torch.float64)]
    d = Demonstrations(values, dt=0.1, channels=["x"], metadata=meta)
    back = load(save(d, tmp_path / "ids.csv"))
    assert [m["demo"] for m in back.metadata] == ["subject 1, trial 2", 'the "good" one']
    assert_same(d, back, metadata=False)
    # ids that would not read back as themselves (a "#" line is a comment) give way to 0 .. B-1
    d = Demonstrations(d.values, d.times, channels=["x"], metadata=[{"demo": "#1"}, {"demo": "x"}])
    assert [m["demo"] for m in load(save(d, tmp_path / "hash.csv")).metadata] == [0, 1]


# ------------------------------------------------------------------------------------------ reading CSVs


def test_folder_of_csvs_uneven_stamps_different_lengths_and_column_orders(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    write(folder / "trial10.csv", "time [s],fx (N),q0 [rad]\n0.0,1,10\n0.013,2,11\n0.021,3,12\n0.05,4,13\n")
    write(folder / "trial2.csv", "time [s],q0 [rad],fx (N)\n5.0,-1,7\n5.5,-2,8\n")
    write(folder / "notes.txt", "not a demo\n")
    write(folder / ".trial0.csv", "garbage\n")  # hidden (an editor's or macOS's): skipped
    d = load(folder)
    # natural order: trial2 before trial10; trial10's columns reordered to the first file's
    assert [os.path.basename(m["source"]) for m in d.metadata] == ["trial2.csv", "trial10.csv"]
    assert len(d) == 2 and d.channels == ("q0", "fx") and d.units == {"fx": "N", "q0": "rad"}
    assert d.lengths == [2, 4]
    np.testing.assert_array_equal(d.values[0].numpy(), [[-1, 7], [-2, 8]])
    np.testing.assert_array_equal(d.times[0].numpy(), [5.0, 5.5])
    np.testing.assert_array_equal(d.times[1].numpy(), [0.0, 0.013, 0.021, 0.05])
    np.testing.assert_array_equal(d.values[1].numpy(), [[10, 1], [11, 2], [12, 3], [13, 4]])


def test_long_csv_with_a_named_demo_column_units_subset_and_time_unit(tmp_path):
    p = write(tmp_path / "long.csv",
              "trial,stamp [ms],fx (N),fy (N),label,q0 [rad]\n"
              "a,0,1,2,start,9\na,10,1.5,2.5,mid,9\na,25,2,3,end,9\n"
              "b,100,-1,-2,start,8\nb,120,-3,-4,end,8\n")
    d = read_csv(p, demo_column="trial", channels=["f*", "q0"])  # the text column is not read
    assert [m["demo"] for m in d.metadata] == ["a", "b"]
    assert d.channels == ("fx", "fy", "q0") and d.units == {"fx": "N", "fy": "N", "q0": "rad"}
    np.testing.assert_allclose(d.times[0].numpy(), [0.0, 0.01, 0.025], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(d.values[1].numpy(), [[-1, -2, 8], [-3, -4, 8]])
    assert load(p, demo_column="trial", channels=["fy"], time_unit="s").durations.tolist() == [25.0, 20.0]
    raises_naming(p, "no demo column 'subject'", load, p, demo_column="subject", channels=["fx"])
    raises_naming(p, r"no channel matches 'tau\*'", load, p, demo_column="trial", channels=["tau*"])


def test_time_column_choice_and_dt(tmp_path):
    p = write(tmp_path / "no_time.csv", "a,b\n1,2\n3,4\n5,6\n")
    raises_naming(p, r"no time column.*\['a', 'b'\].*time_column=.*dt=", load, p)
    d = load(p, dt=0.01)
    np.testing.assert_allclose(d.times[0].numpy(), [0.0, 0.01, 0.02])
    assert d.channels == ("a", "b")
    d = load(p, time_column="b")
    assert d.channels == ("a",) and d.times[0].tolist() == [2.0, 4.0, 6.0]
    both = write(tmp_path / "both.csv", "t,time,a\n0,0,1\n1,1,2\n")
    raises_naming(both, r"several columns could be the time: \['t', 'time'\]", load, both)
    assert load(both, time_column="time").channels == ("t", "a")
    raises_naming(both, "dt=0.1 given, but the file has a time column", load, both, dt=0.1)


def test_unusual_but_valid_csvs_take_the_reference_reader(tmp_path):
    # BOM, CRLF, comments, blank lines, a quoted header cell with a comma, quoted numbers
    text = '\ufeff# exported by a logger\r\n\r\nt,"f, x (N)",y\r\n0,"1.5",2\r\n\r\n# pause\r\n1,2.5,3\r\n'
    p = write(tmp_path / "odd.csv", text)
    d = load(p)
    assert d.channels == ("f, x", "y") and d.units["f, x"] == "N"
    np.testing.assert_array_equal(d.values[0].numpy(), [[1.5, 2], [2.5, 3]])
    # line numbers count the comments and blank lines
    bad = write(tmp_path / "odd_bad.csv", text.replace("1,2.5,3", "1,2.5,oops"))
    raises_naming(bad, r"line 7, column 3 \('y'\): 'oops' is not a number", load, bad)


def test_fast_and_reference_readers_agree(tmp_path, rng):
    a = rng.standard_normal((200, 3))
    a[:, 0] = np.arange(200) * 0.01
    body = "\n".join(",".join(repr(x) for x in row) for row in a.tolist())
    fast = load(write(tmp_path / "fast.csv", "t,a,b\n" + body + "\n"))
    slow = load(write(tmp_path / "slow.csv", "t,a,b\n" + body + "\n# trailing comment\n"))
    assert torch.equal(fast.values[0], slow.values[0]) and torch.equal(fast.times[0], slow.times[0])
    np.testing.assert_array_equal(fast.values[0].numpy(), a[:, 1:])


# ------------------------------------------------------------------------------------------ bad CSVs


BAD_CSVS = {
    "missing_time": ("a,b\n1,2\n3,4\n", r"no time column"),
    "ragged_short": ("t,a,b\n0,1,2\n1,2\n2,3,4\n", r"line 3 has 2 cells where the header \(line 1\) has 3"),
    "ragged_long": ("t,a\n0,1\n1,2,3\n2,3\n", r"line 3 has 3 cells where the header \(line 1\) has 2"),
    "non_numeric": ("t,a,b\n0,1,2\n1,x,3\n", r"line 3, column 2 \('a'\): 'x' is not a number"),
    "non_monotonic": ("t,a\n0,1\n2,2\n1,3\n", r"non-monotonic \(decreasing\) stamps on lines 3 and 4"),
    "duplicate": ("t,a\n0,1\n1,2\n1,3\n", r"duplicate stamps on lines 3 and 4"),
    "nan_row": ("t,a,b\n0,1,2\n1,nan,3\n2,4,5\n", r"NaN/inf .* lines \[3\] .*columns \['a'\].*drop_nan=True"),
    "empty_cell": ("t,a,b\n0,1,2\n1,,3\n2,4,5\n", r"lines \[3\] .*columns \['a'\]"),
    "nan_time": ("t,a\n0,1\nnan,2\n2,3\n", r"lines \[3\] .*columns \['t'\]"),
    "empty_file": ("", r"is empty"),
    "blank_file": ("\n\n  \n", r"is empty"),
    "header_only": ("t,a\n", r"no data rows"),
    "one_sample": ("t,a\n0,1\n", r"has 1 sample \(line 2\)"),
    "one_sample_demo": ("demo,t,a\n0,0,1\n0,1,1\nb,0,1\n", r"demo 'b' has 1 sample \(line 4\)"),
    "no_header": ("0,1\n1,2\n", r"looks like data, not a header"),
    "not_contiguous": ("demo,t,a\n0,0,1\n0,1,1\n1,0,1\n1,1,1\n0,2,1\n", r"demo '0'.*lines 2-3 and again from line 6"),
    "empty_demo_id": ("demo,t,a\n0,0,1\n,1,1\n", r"empty 'demo' \(demo id\) cells on lines \[3\]"),
    "ns_stamps": ("t,a\n1700000000000000000,1\n1700000000010000000,2\n", r"too large for seconds.*time_unit='ns'"),
    "bad_time_unit": ("t [fortnights],a\n0,1\n1,2\n", r"unit 'fortnights'"),
    "semicolons": ("t;a\n0;1\n1;2\n", r"delimiter=';'"),
    "empty_header_cell": (",t,a\n0,0,1\n1,1,2\n", r"header cells \[1\] .* are empty"),
    "duplicate_names": ("t,a [m],a [mm]\n0,1,2\n1,2,3\n", r"names columns \['a'\] more than once"),
}


@pytest.mark.parametrize("case", sorted(BAD_CSVS))
def test_bad_csv_errors_name_the_file_and_the_problem(tmp_path, case):
    text, pattern = BAD_CSVS[case]
    p = write(tmp_path / f"bad_{case}.csv", text)
    raises_naming(p, pattern, load, p)


def test_drop_nan_drops_reports_and_records(tmp_path):
    p = write(tmp_path / "gaps.csv", "demo,t,a,b\n0,0,1,2\n0,1,,3\n0,2,4,5\n0,3,inf,1\n1,0,1,1\n1,1,2,2\n")
    with pytest.warns(DroppedRowsWarning, match=re.escape(str(p)) + r": dropped 2 rows .*lines \[3, 5\]"):
        d = load(p, drop_nan=True)
    assert [m["dropped_rows"] for m in d.metadata] == [[3, 5], []]
    np.testing.assert_array_equal(d.values[0].numpy(), [[1, 2], [4, 5]])
    assert d.times[0].tolist() == [0.0, 2.0]
    # with dt, the kept samples keep their own times
    q = write(tmp_path / "gaps_dt.csv", "a\n1\nnan\n3\n4\n")
    with pytest.warns(DroppedRowsWarning, match="dropped 1 rows"):
        e = load(q, dt=0.5, drop_nan=True)
    assert e.times[0].tolist() == [0.0, 1.0, 1.5]
    # a NaN in a column that is not read is no reason to drop the row
    assert load(p, channels=["b"]).lengths == [4, 2]


def test_folder_errors(tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    raises_naming(folder, "holds no .csv files", load, folder)
    write(folder / "a.csv", "t,q0,q1\n0,1,2\n1,2,3\n")
    write(folder / "b.csv", "t,q0,q2\n0,1,2\n1,2,3\n")
    msg = raises_naming(folder, r"b.csv has channels \['q0', 'q2'\] but a.csv has \['q0', 'q1'\]", read_csv_folder, folder)
    assert "missing ['q1'], extra ['q2']" in msg
    assert load(folder, channels=["q0"]).lengths == [2, 2]  # the common channel can be chosen
    write(folder / "b.csv", "t,q0 [deg],q1\n0,1,2\n1,2,3\n")
    raises_naming(folder, r"'q0' is in \[deg\] in b.csv but in \[\] in a.csv", load, folder)
    write(folder / "b.csv", "t,q0,q1\n0,1,2\n1,1,3\n1,2,3\n")  # an error inside one file names that file
    raises_naming(folder / "b.csv", "duplicate stamps on lines 3 and 4", load, folder)


# ------------------------------------------------------------------------------------------ simulator Dataset


def sim_dataset(rng, with_t=True, rate=100.0):
    rec = Recorder()
    for n in (20, 33):
        for k in range(n):
            row = dict(q=rng.standard_normal(7), ft=rng.standard_normal(6), qd=rng.standard_normal(7))
            if with_t:
                row["t"] = k / rate
            rec.record(**row)
        rec.end_demo()
    return rec.dataset(model="arm7", seed=3, rate=rate)


@pytest.mark.parametrize("suffix", [".pt", ".npz"])
def test_simulator_dataset_layout(tmp_path, rng, suffix):
    ds = sim_dataset(rng)
    p = ds.save(tmp_path / f"sim{suffix}")
    d = load(p, fields=["q", "ft"])
    assert d.channels == tuple([f"q{k}" for k in range(7)] + [f"ft{k}" for k in range(6)])
    assert d.units["q0"] == "rad" and d.units["ft0"] == "N" and d.units["ft5"] == "N m"
    assert d.lengths == [20, 33] and d.dtype == torch.float64
    for i, demo in enumerate(ds.demos):
        np.testing.assert_array_equal(d.values[i].numpy(), np.concatenate([demo["q"], demo["ft"]], 1))
        np.testing.assert_array_equal(d.times[i].numpy(), demo["t"])
        assert d.metadata[i] == {"model": "arm7", "seed": 3, "rate": 100.0, "source": str(p), "demo": i}
    assert load(p, fields="qd", channels=["qd6"]).channels == ("qd6",)
    raises_naming(p, r"pick the fields .* \['ft', 'q', 'qd', 't'\]", load, p)
    raises_naming(p, r"unknown fields \['tau'\]", load, p, fields=["q", "tau"])


def test_simulator_times_from_the_rate(tmp_path, rng):
    ds = sim_dataset(rng, with_t=False, rate=50.0)
    d = from_sim_dataset(ds, ["q"])
    np.testing.assert_allclose(d.times[1].numpy(), np.arange(33) / 50.0)
    assert load(ds.save(tmp_path / "sim.npz"), fields=["q"], dt=0.1).durations.tolist() == pytest.approx([1.9, 3.2])
    rs = ds.resample(10)  # its rate no longer gives the sample times
    p = rs.save(tmp_path / "resampled.pt")
    raises_naming(p, "resampled to 10 steps", load, p, fields=["q"])


# ------------------------------------------------------------------------------------------ LASA .mat


def lasa_cells(rng, lengths=(50, 64)):
    cells = np.empty((1, len(lengths)), dtype=object)
    for i, n in enumerate(lengths):
        dt = 0.01 + 0.001 * i
        t = np.arange(n) * dt
        pos = np.cumsum(rng.standard_normal((2, n)), 1) * 5.0 - 40.0
        vel = np.gradient(pos, dt, axis=1)
        cells[0, i] = {"pos": pos, "t": t[None], "vel": vel, "acc": np.gradient(vel, dt, axis=1), "dt": dt}
    return cells


def test_lasa_mat_in_the_real_layout(tmp_path, rng):
    cells = lasa_cells(rng)
    p = tmp_path / "Angle.mat"
    scipy.io.savemat(p, {"demos": cells, "dt": 0.01})  # 1xN cell of structs, as distributed
    d = load(p)
    assert d.channels == ("x", "y") and d.units == {"x": "mm", "y": "mm"}
    assert d.lengths == [50, 64]
    for i in range(2):
        np.testing.assert_array_equal(d.values[i].numpy(), cells[0, i]["pos"].T)
        np.testing.assert_array_equal(d.times[i].numpy(), cells[0, i]["t"][0])
        assert d.metadata[i] == {"source": str(p), "demo": i, "name": "Angle", "dt": cells[0, i]["dt"]}
    full = read_lasa_mat(p, derivatives=True)
    assert full.channels == ("x", "y", "vx", "vy", "ax", "ay") and full.units["ax"] == "mm/s^2"
    np.testing.assert_array_equal(full.values[1][:, 2:4].numpy(), cells[0, 1]["vel"].T)
    # a struct array (rather than a cell array of structs) reads the same
    rec = np.empty((1, 2), dtype=[(k, object) for k in ("pos", "t", "vel", "acc", "dt")])
    for i in range(2):
        for k in rec.dtype.names:
            rec[0, i][k] = cells[0, i][k]
    q = tmp_path / "Struct.mat"
    scipy.io.savemat(q, {"demos": rec})
    assert_same(d, load(q), metadata=False)


def test_lasa_mat_errors(tmp_path, rng):
    p = tmp_path / "other.mat"
    scipy.io.savemat(p, {"x": np.zeros(3)})
    raises_naming(p, r"no variable 'demos' .* \['x'\]", load, p)
    cells = lasa_cells(rng)
    cells[0, 1]["t"] = cells[0, 1]["t"][:, :-1]
    q = tmp_path / "short_t.mat"
    scipy.io.savemat(q, {"demos": cells})
    raises_naming(q, r"demo 1: pos is \(2, 64\); expected \(2, 63\)", load, q)
    r = write(tmp_path / "fake.mat", "not a mat file")
    raises_naming(r, "not a readable .mat file", load, r)


# ------------------------------------------------------------------------------------------ other bad files


def test_bad_npz_and_pt_files(tmp_path, rng):
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    raises_naming(other, r"neither torchprim's layout .* \['x'\]", load, other)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 truncated")
    raises_naming(broken, "not a readable .npz", load, broken)
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    raises_naming(tensor, r"holds a Tensor: neither torchprim's layout", load, tensor)
    junk = write(tmp_path / "junk.pt", "junk")
    raises_naming(junk, "not a readable .pt", load, junk)
    ours = save(make_demos(rng), tmp_path / "ours.npz")
    raises_naming(ours, "fields= picks the fields of a simulator dataset", load, ours, fields=["q"])


def test_dispatch_and_options(tmp_path, rng):
    p = write(tmp_path / "data.txt", "t,a\n0,1\n1,2\n")
    raises_naming(p, r"unknown file type '.txt'; supported are \['.bag', '.csv',", load, p)
    assert load(p, format="csv").channels == ("a",)
    with pytest.raises(ValueError, match="unknown format 'xls'"):
        load(p, format="xls")
    with pytest.raises(TypeError, match=r"the 'csv' format takes no option \['fields'\]"):
        load(p, format="csv", fields=["q"])
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        load(tmp_path / "nowhere.csv")
    with pytest.raises(ValueError, match=r"cannot save to '.xlsx'"):
        save(make_demos(rng), tmp_path / "x.xlsx")
    with pytest.raises(TypeError, match="Demonstrations"):
        save({"q": torch.zeros(3, 1)}, tmp_path / "x.npz")


def test_ros_bags_are_delegated(tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("torchprim.data.rosbag")
    fake.read_bag = lambda path, **options: calls.append((str(path), options)) or "demos"
    monkeypatch.setitem(sys.modules, "torchprim.data.rosbag", fake)
    bag = tmp_path / "run.bag"
    bag.write_bytes(b"")
    folder = tmp_path / "ros2_bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert load(bag, topics=["/joint_states"]) == "demos"
    assert load(folder, topics="/wrench", rate=100.0) == "demos"
    assert calls == [(str(bag), {"topics": ["/joint_states"]}), (str(folder), {"topics": "/wrench", "rate": 100.0})]
    monkeypatch.setitem(sys.modules, "torchprim.data.rosbag", None)  # the module cannot be imported
    with pytest.raises(ImportError, match="torchprim.data.rosbag"):
        load(bag, topics=["/a"])


# ------------------------------------------------------------------------------------------ writing


@pytest.mark.parametrize("name", ["d.npz", "d.pt", "d.csv"])
def test_existing_files_are_not_overwritten_unless_asked(tmp_path, rng, name):
    d = make_demos(rng)
    p = save(d, tmp_path / name)
    before = p.read_bytes()
    with pytest.raises(FileExistsError, match=re.escape(str(p)) + ".*overwrite=True"):
        save(d[:1], p)
    assert p.read_bytes() == before
    save(d[:1], p, overwrite=True)
    assert len(load(p)) == 1


def test_csv_folder_overwrite_rules(tmp_path, rng):
    d = make_demos(rng)
    folder = save(d, tmp_path / "out")
    with pytest.raises(FileExistsError, match="already holds CSV files"):
        save(d, folder)
    save(d[:2], folder, overwrite=True)  # the stale demo_002.csv of the larger save goes
    assert sorted(os.listdir(folder)) == ["demo_000.csv", "demo_001.csv"]
    assert_same(d[:2], load(folder), metadata=False)
    write(folder / "mine.csv", "t,a\n0,1\n1,2\n")  # a file save did not write is never removed
    raises_naming(folder, r"other CSV files \['mine.csv'\]", save, d, folder, overwrite=True)
    assert (folder / "mine.csv").exists()


def test_writes_are_atomic(tmp_path, rng, monkeypatch):
    d = make_demos(rng)
    bad = Demonstrations(d.values, d.times, channels=d.channels, metadata=[{"obj": object()}, {}, {}])
    for name in ("x.npz", "x.pt"):
        with pytest.raises(ValueError, match="metadata of demo 0 cannot be saved"):
            save(bad, tmp_path / name)
    assert os.listdir(tmp_path) == []  # no file, no temporary left behind
    p = save(d, tmp_path / "keep.npz")
    before = p.read_bytes()
    with pytest.raises(ValueError):
        save(bad, p, overwrite=True)
    assert p.read_bytes() == before  # the old file survives a failed overwrite
    # a new folder appears whole or not at all
    calls = []

    def failing(path, text):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full")
        return formats.atomic_write_bytes(path, text.encode())

    monkeypatch.setattr(formats, "atomic_write_text", failing)
    with pytest.raises(OSError, match="disk full"):
        write_csv_folder(d, tmp_path / "folder")
    assert sorted(os.listdir(tmp_path)) == ["keep.npz"]


def test_csv_writer_refuses_names_it_cannot_read_back(tmp_path):
    d = Demonstrations([torch.zeros(3, 2, dtype=torch.float64)], dt=0.1, channels=["Time", "a"])
    with pytest.raises(ValueError, match=r"\['Time'\] would be read back as time columns"):
        save(d, tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()


def test_value_checks_of_a_file_are_skipped_with_validation_off(tmp_path):
    """Refusing NaN rows and unordered stamps are value checks: with validation off a file loads as
    it is (drop_nan still drops, it is asked for); structural errors (ragged rows) still raise."""
    import torchprim as tp

    unordered = write(tmp_path / "unordered.csv", "t,a\n0,1\n2,2\n1,3\n")
    gaps = write(tmp_path / "gaps_off.csv", "t,a,b\n0,1,2\n1,nan,3\n2,4,5\n")
    ragged = write(tmp_path / "ragged_off.csv", "t,a,b\n0,1,2\n1,2\n2,3,4\n")
    with tp.validate_args(False):
        assert load(unordered).times[0].tolist() == [0.0, 2.0, 1.0]
        assert bool(torch.isnan(load(gaps).values[0][1, 0]))
        with pytest.warns(DroppedRowsWarning, match="dropped 1 rows"):
            assert load(gaps, drop_nan=True).lengths == [2]
        with pytest.raises(ValueError, match="cells where the header"):
            load(ragged)
    with pytest.raises(ValueError, match="non-monotonic"):
        load(unordered)
