import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shared_figures import ETH_UCY_TEST

from pishgu_edge.datasets import (
    US101_TEST,
    US101_VAL,
    load_windows,
    sgan_windows,
    us101_split_of,
    us101_windows,
    vehicle_windows,
    windows_from_rows,
)
from pishgu_edge.errors import DataError
from pishgu_edge.formats import default_domain, detect_kind
from pishgu_edge.metrics import ade, constant_velocity, fde, rmse_at
from pishgu_edge.readers import TrackRows, read_mot, read_sgan, read_us101, read_vehicle_csv
from pishgu_edge.windows import Windows, concat_windows


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _check_windows(w: Windows) -> None:
    assert w.obs.dtype == np.float32 and w.fut.dtype == np.float32
    assert w.scene.dtype == np.int64 and w.track.dtype == np.int64
    assert w.scene_starts[0] == 0 and w.scene_starts[-1] == w.n_samples
    assert np.all(np.diff(w.scene) >= 0)
    assert np.array_equal(np.repeat(np.arange(w.n_scenes), w.scene_sizes()), w.scene)
    assert len(w.scene_source) == w.n_scenes == w.scene_frame.shape[0]


# ---------------------------------------------------------------------------------------------
# Social-GAN
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("split", sorted(ETH_UCY_TEST))
def test_eth_ucy_test_counts(shared, split):
    n, s, mean, mx = ETH_UCY_TEST[split]
    w = sgan_windows(shared / "data" / "eth_ucy" / split / "test")
    assert (w.n_samples, w.n_scenes) == (n, s)
    assert (w.t_in, w.t_out) == (8, 12)
    assert round(float(w.scene_sizes().mean()), 2) == mean and w.scene_sizes().max() == mx
    assert w.scene_sizes().min() >= 2
    _check_windows(w)


def _sgan_reference(path: Path, seq_len: int = 20):
    """Social-GAN's TrajectoryDataset loop written out plainly (first/last-frame presence rule)."""
    data = np.array([[float(v) for v in ln.split()] for ln in path.read_text().splitlines() if ln.strip()])
    frames = np.unique(data[:, 0]).tolist()
    frame_data = [data[data[:, 0] == f] for f in frames]
    scenes = []
    for idx in range(0, len(frames) - seq_len + 1):
        seq = np.concatenate(frame_data[idx:idx + seq_len])
        kept = []
        for pid in np.unique(seq[:, 1]):
            ped = np.around(seq[seq[:, 1] == pid], decimals=4)
            front = frames.index(ped[0, 0]) - idx
            end = frames.index(ped[-1, 0]) - idx + 1
            if end - front != seq_len:
                continue
            kept.append(ped[:, 2:])
        if len(kept) > 1:
            scenes.append((frames[idx], np.stack(kept)))
    return scenes


def test_sgan_matches_reference_loop(shared):
    path = shared / "data" / "eth_ucy" / "eth" / "test" / "biwi_eth.txt"
    ref = _sgan_reference(path)
    w = sgan_windows(path)
    assert w.n_scenes == len(ref)
    for sc, (f0, xy) in zip(w.scenes(), ref):
        assert sc.first_frame == f0
        np.testing.assert_array_equal(np.concatenate([sc.obs, sc.fut], axis=1), xy.astype(np.float32))


def test_sgan_construction_small(tmp_path):
    # frame ids with irregular steps; ped 1 and 2 everywhere, ped 3 has a gap, ped 4 alone late
    frames = [0, 10, 30, 35, 100, 101]
    lines = []
    for k, f in enumerate(frames):
        lines.append(f"{f}\t1\t{k * 1.000049:.6f}\t0")
        lines.append(f"{f} 2 {k} 1.0")
        if f != 30:
            lines.append(f"{f}\t3.0\t{k}\t2")
    lines.append("102 4 0 0")
    p = _write(tmp_path / "a.txt", "\n".join(lines) + "\n\n")
    w = sgan_windows(p, t_in=2, t_out=1)
    # windows of 3 distinct frames: starts 0,10,30,35 have peds 1,2 (+3 where no gap); 101 -> ped 4 only
    assert list(w.scene_frame) == [0, 10, 30, 35]
    assert list(w.scene_sizes()) == [2, 2, 2, 3]
    assert list(w.track) == [1, 2, 1, 2, 1, 2, 1, 2, 3]
    # rounded to 4 decimals, then float32
    assert w.obs[0, 1, 0] == np.float32(round(1.000049, 4))
    assert w.scene_source == (str(p),) * 4
    # a folder reads every *.txt in sorted order
    _write(tmp_path / "b.txt", "\n".join(lines))
    _write(tmp_path / "notes.md", "ignored")
    wf = sgan_windows(tmp_path, t_in=2, t_out=1)
    assert wf.n_scenes == 8 and wf.scene_source[0].endswith("a.txt") and wf.scene_source[-1].endswith("b.txt")


def _naive_windows(frame, track, xy, length, min_subjects=2):
    frames = sorted(set(frame))
    table = {(f, t): p for f, t, p in zip(frame, track, xy)}
    out = []
    for s in range(len(frames) - length + 1):
        win = frames[s:s + length]
        kept = [(t, [table[(f, t)] for f in win]) for t in sorted(set(track))
                if all((f, t) in table for f in win)]
        if len(kept) >= min_subjects:
            out.append((win[0], kept))
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 12), st.integers(0, 4)), min_size=0, max_size=50, unique=True),
       st.integers(1, 3), st.integers(1, 2), st.randoms(use_true_random=False))
def test_windows_from_rows_matches_naive(cells, t_in, t_out, rnd):
    rnd.shuffle(cells)
    frame = [f * 7 + 3 for f, _ in cells]  # ids that are not consecutive integers
    track = [t for _, t in cells]
    xy = [(rnd.uniform(-5, 5), rnd.uniform(-5, 5)) for _ in cells]
    rows = TrackRows(np.array(frame, np.int64).reshape(-1), np.array(track, np.int64).reshape(-1),
                     np.array(xy, np.float64).reshape(-1, 2), np.arange(1, len(cells) + 1), "h")
    w = windows_from_rows(rows, t_in, t_out)
    ref = _naive_windows(frame, track, xy, t_in + t_out)
    assert w.n_scenes == len(ref)
    for sc, (f0, kept) in zip(w.scenes(), ref):
        assert sc.first_frame == f0
        assert list(sc.track) == [t for t, _ in kept]
        want = np.array([p for _, p in kept], np.float32)
        np.testing.assert_array_equal(np.concatenate([sc.obs, sc.fut], axis=1), want)


@pytest.mark.parametrize("text, match", [
    ("0\t1\t2.0\t3.0\n10\t1\t2.0\n", r"a\.txt:2: expected 4 fields"),
    ("0\t1\t2.0\tx\n", r"a\.txt:1: expected numbers"),
    ("0\t1.5\t2.0\t3.0\n", r"a\.txt:1: pedestrian id 1.5 is not an integer"),
    ("0.5\t1\t2.0\t3.0\n", r"a\.txt:1: frame id"),
    ("0\t1\tnan\t3.0\n", r"a\.txt:1: non-finite"),
    ("0\t1\t2\t3\n0\t2\t2\t3\n\n0\t1\t5\t5\n", r"a\.txt:4: track 1 appears twice in frame 0 \(also line 1\)"),
])
def test_read_sgan_errors(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_sgan(_write(tmp_path / "a.txt", text))


def test_sgan_missing(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        sgan_windows(tmp_path / "nope")
    with pytest.raises(DataError, match=r"no \*\.txt"):
        sgan_windows(tmp_path)
    with pytest.raises(DataError, match="cannot open"):
        read_sgan(tmp_path / "nope.txt")
    with pytest.raises(DataError, match="t_in must be a positive integer"):
        windows_from_rows(read_sgan(_write(tmp_path / "a.txt", "0 1 2 3\n")), t_in=0)


def test_read_sgan_rows(tmp_path):
    r = read_sgan(_write(tmp_path / "a.txt", "780\t1.0\t8.46\t3.59\n790 1 9.57   3.79\n"))
    assert list(r.frame) == [780, 790] and list(r.track) == [1, 1] and list(r.line) == [1, 2]
    np.testing.assert_array_equal(r.xy, [[8.46, 3.59], [9.57, 3.79]])


# ---------------------------------------------------------------------------------------------
# Windows helpers
# ---------------------------------------------------------------------------------------------
def _toy(n_scenes, size, t_in=2, t_out=3, src="s", off=0.0):
    n = n_scenes * size
    obs = (np.arange(n * t_in * 2, dtype=np.float32).reshape(n, t_in, 2) + off)
    fut = np.zeros((n, t_out, 2), np.float32) + off
    return Windows(obs=obs, fut=fut, scene=np.repeat(np.arange(n_scenes), size).astype(np.int64),
                   scene_starts=np.arange(0, n + 1, size).astype(np.int64), track=np.arange(n).astype(np.int64),
                   scene_source=(src,) * n_scenes, scene_frame=np.arange(n_scenes).astype(np.int64) * 10)


def test_concat_and_take():
    a, b = _toy(2, 3, src="a"), _toy(3, 2, src="b", off=100.0)
    c = concat_windows([a, b])
    _check_windows(c)
    assert (c.n_samples, c.n_scenes) == (12, 5)
    assert list(c.scene_starts) == [0, 3, 6, 8, 10, 12]
    assert c.scene_source == ("a", "a", "b", "b", "b")
    np.testing.assert_array_equal(c.get_scene(2).obs, b.get_scene(0).obs)
    assert c.get_scene(-1).index == 4
    assert concat_windows([a]) is a
    t = c.take_scenes([4, 0])
    _check_windows(t)
    assert list(t.scene_sizes()) == [2, 3] and t.scene_source == ("b", "a")
    np.testing.assert_array_equal(t.obs[:2], b.get_scene(2).obs)
    assert [s.index for s in c] == list(range(5))
    with pytest.raises(DataError, match="horizons differ"):
        concat_windows([a, _toy(1, 2, t_out=4)])
    with pytest.raises(DataError):
        concat_windows([])
    with pytest.raises(IndexError):
        c.scene_slice(5)
    e = Windows.empty(8, 12)
    assert e.n_samples == 0 and e.n_scenes == 0 and e.t_out == 12


def test_windows_validates():
    a = _toy(2, 3)
    with pytest.raises(DataError):
        Windows(a.obs, a.fut[:-1], a.scene, a.scene_starts, a.track, a.scene_source, a.scene_frame)
    with pytest.raises(DataError):
        Windows(a.obs, a.fut, a.scene, np.array([0, 4, 5]), a.track, a.scene_source, a.scene_frame)


# ---------------------------------------------------------------------------------------------
# MOT
# ---------------------------------------------------------------------------------------------
def test_read_mot(tmp_path):
    p = _write(tmp_path / "t.txt", "1,3,10,20,4,8,0.9,-1,-1,-1\n1, 4, 0, 0, 2, 2, 1\n\n2,3,11,20,4,8\n")
    r = read_mot(p)
    assert list(r.frame) == [1, 1, 2] and list(r.track) == [3, 4, 3] and list(r.line) == [1, 2, 4]
    np.testing.assert_allclose(r.xy, [[12, 28], [1, 2], [13, 28]])
    np.testing.assert_allclose(read_mot(p, anchor="center").xy, [[12, 24], [1, 1], [13, 24]])
    with pytest.raises(DataError, match="anchor"):
        read_mot(p, anchor="top")


@pytest.mark.parametrize("text, match", [
    ("1,3,10,20,4\n", r"t\.txt:1: expected at least 6"),
    ("1,3,10,20,4,8\n2,-1,0,0,1,1\n", r"t\.txt:2: track id -1"),
    ("1,3,a,20,4,8\n", r"t\.txt:1: expected numbers"),
    ("1,3,1,20,-4,8\n", r"t\.txt:1: negative box"),
    ("1,3,1,20,4,8\n1,3,1,20,4,8\n", r"t\.txt:2: track 3 appears twice in frame 1"),
])
def test_read_mot_errors(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_mot(_write(tmp_path / "t.txt", text))


# ---------------------------------------------------------------------------------------------
# US-101
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def us101_csv(shared):
    return shared / "data" / "ngsim_us101_commonroad" / "us101_scenarios.csv"


@pytest.fixture(scope="module")
def us101_all(us101_csv):
    return us101_windows(us101_csv, split="all")


def test_us101_all_counts_and_cv(us101_all):
    w = us101_all
    _check_windows(w)
    assert (w.n_samples, w.t_in, w.t_out) == (6136, 15, 25)
    assert w.scene_sizes().min() >= 2
    assert np.all(w.scene_frame % 5 == 0)
    pred = constant_velocity(w.obs, 25)
    assert ade(pred, w.fut) == pytest.approx(0.807, abs=0.002)
    assert fde(pred, w.fut) == pytest.approx(1.906, abs=0.002)
    np.testing.assert_allclose(rmse_at(pred, w.fut, 10.0, [0.5, 1.0, 1.5, 2.0, 2.5]),
                               [0.282, 0.706, 1.207, 1.783, 2.439], atol=0.002)


def test_us101_split(us101_csv, us101_all):
    names = set(us101_all.scene_source)
    assert len(set(US101_TEST) | set(US101_VAL)) == len(US101_TEST) + len(US101_VAL)
    assert set(US101_TEST) <= names and set(US101_VAL) <= names
    sizes = {}
    for split in ("train", "val", "test"):
        w = us101_windows(us101_csv, split=split)
        assert all(us101_split_of(s) == split for s in w.scene_source)
        sizes[split] = w.n_samples
    assert sum(sizes.values()) == 6136
    assert sizes == {"train": 4313, "val": 615, "test": 1208}
    with pytest.raises(DataError, match="split must be one of"):
        us101_windows(us101_csv, split="dev")


HEADER = "scenario,obstacle_id,type,length_m,width_m,time_step,x_m,y_m,orientation_rad,velocity_mps,accel_mps2\n"


def _us_rows(n_veh=3, steps=45, scen="S"):
    out = []
    for t in range(steps):
        for v in range(n_veh):
            out.append(f"{scen},{v + 1},car,4,2,{t},{t * 1.1 + v:.3f},{-t * 0.5:.3f},0,10,0\n")
    return out


def test_us101_small_and_unsorted(tmp_path):
    rows = _us_rows() + _us_rows(n_veh=1, scen="T")
    p = _write(tmp_path / "a.csv", HEADER + "".join(rows))
    w = us101_windows(p, split="all")
    # 45 steps, windows of 40 starting at 0 and 5; scenario T has a single vehicle -> dropped
    assert list(w.scene_frame) == [0, 5] and list(w.scene_sizes()) == [3, 3]
    assert w.scene_source == ("S", "S")
    np.testing.assert_allclose(w.obs[0, :, 0], np.arange(15) * 1.1, rtol=1e-6)
    random.Random(0).shuffle(rows)
    q = _write(tmp_path / "b.csv", HEADER + "".join(rows))
    w2 = us101_windows(q, split="all")
    np.testing.assert_array_equal(w2.obs, w.obs)
    np.testing.assert_array_equal(w2.fut, w.fut)
    # a vehicle missing one step is no subject of windows spanning it
    gap = [r for r in _us_rows() if not r.startswith("S,2,car,4,2,20,")]
    w3 = us101_windows(_write(tmp_path / "c.csv", HEADER + "".join(gap)), split="all")
    assert list(w3.track) == [1, 3, 1, 3]


@pytest.mark.parametrize("text, match", [
    ("scenario,obstacle_id,x_m,y_m\nS,1,0,0\n", r"c\.csv:1: missing column\(s\) time_step"),
    (HEADER + "S,1,car,4,2,0,1.0,2.0,0,0,0\nS,1,car,4,2,0,1.0,2.5,0,0,0\n", r"c\.csv:3: duplicate row"),
    (HEADER + "S,1,car,4,2,zero,1.0,2.0,0,0,0\n", r"c\.csv:2: expected numbers"),
    (HEADER + "S,1,car,4,2,0.5,1.0,2.0,0,0,0\n", r"c\.csv:2: time_step"),
    (HEADER + "S,1,car\n", r"c\.csv:2: expected 11 fields"),
    (HEADER + "S,1,car,4,2,0,inf,2.0,0,0,0\n", r"c\.csv:2: non-finite"),
    ("", "empty file"),
])
def test_us101_errors(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_us101(_write(tmp_path / "c.csv", text))


# ---------------------------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------------------------
def test_load_windows_dispatch(tmp_path):
    rows = _us_rows()
    csv_p = _write(tmp_path / "u.csv", HEADER + "".join(rows))
    assert detect_kind(csv_p) == "us101"
    assert default_domain(csv_p).name == "us101"
    assert load_windows(csv_p, "us101", split="all").n_samples == 6
    assert load_windows(csv_p, split="test").n_samples == 0  # "S" is no test scenario
    with pytest.raises(DataError, match="10 Hz"):
        load_windows(csv_p, "zara1")
    d = tmp_path / "zara1" / "test"
    d.mkdir(parents=True)
    _write(d / "x.txt", "".join(f"{f * 10}\t{i}\t{f}\t{i}\n" for f in range(21) for i in (1, 2)))
    assert detect_kind(d) == "sgan" and detect_kind(d / "x.txt") == "sgan"
    assert default_domain(d).name == "zara1"
    w = load_windows(d)
    assert (w.n_samples, w.n_scenes, w.t_in, w.t_out) == (4, 2, 8, 12)
    mot = _write(tmp_path / "m.txt", "1,3,10,20,4,8,0.9,-1,-1,-1\n")
    with pytest.raises(DataError, match="MOTChallenge"):
        load_windows(mot)
    with pytest.raises(DataError, match="unknown format"):
        load_windows(_write(tmp_path / "j.json", "{}\n"))
    with pytest.raises(DataError, match="no such file"):
        load_windows(tmp_path / "missing.csv")


# ---------------------------------------------------------------------------------------------
# Encoding, absurd values (issue 10, defects 2 and 4)
# ---------------------------------------------------------------------------------------------
SGAN_OK = "0\t1\t1.0\t2.0\n10\t1\t1.5\t2.0\n"
MOT_OK = "1,3,10,20,4,8,0.9,-1,-1,-1\n2,3,11,20,4,8,0.9,-1,-1,-1\n"
US101_OK = "scenario,obstacle_id,time_step,x_m,y_m\nS,1,0,1.0,2.0\nS,1,1,1.5,2.0\n"
VEHICLE_OK = "scenario,frame,id,x,y\nS,0,1,1.0,2.0\nS,1,1,1.5,2.0\n"
READERS = {"sgan": (read_sgan, SGAN_OK), "mot": (read_mot, MOT_OK), "us101": (read_us101, US101_OK),
           "vehicle": (read_vehicle_csv, VEHICLE_OK)}


@pytest.mark.parametrize("kind", sorted(READERS))
def test_a_byte_that_is_not_utf8_is_a_data_error_at_its_line(tmp_path, kind):
    reader, text = READERS[kind]
    lines = text.encode().splitlines(keepends=True)
    path = tmp_path / "f.txt"
    path.write_bytes(lines[0] + lines[1][:3] + b"\xff" + lines[1][3:] + b"".join(lines[2:]))
    assert detect_kind(path) == kind
    with pytest.raises(DataError, match=r"f\.txt:2: byte 0xff at column 4 is not UTF-8"):
        reader(path)


@pytest.mark.parametrize("kind", sorted(READERS))
def test_a_byte_order_mark_is_accepted(tmp_path, kind):
    reader, text = READERS[kind]
    plain, marked = tmp_path / "plain.txt", tmp_path / "bom.txt"
    plain.write_text(text)
    marked.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert detect_kind(marked) == kind
    a, b = reader(plain), reader(marked)
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.line, b.line)


@pytest.mark.parametrize("kind, text, line", [
    ("sgan", "0 1 1.0 2.0\n10 1 1e30 2.0\n", 2),
    ("mot", "1,3,10,20,4,8\n2,3,1e30,20,4,8\n", 2),
    ("mot", "1,3,10,20,1e300,8\n", 1),
    ("us101", "scenario,obstacle_id,time_step,x_m,y_m\nS,1,0,1.0,-2e9\n", 2),
    ("vehicle", "scenario,frame,id,x,y\nS,0,1,1.0,2.0\nS,1,1,3e12,2.0\n", 3),
])
def test_absurd_coordinates_are_a_data_error_for_every_reader(tmp_path, kind, text, line):
    """One validation for eval and predict: a 1e30 coordinate used to give eval a 28-digit ADE."""
    path = _write(tmp_path / "f.txt", text)
    with pytest.raises(DataError, match=rf"f\.txt:{line}: coordinate .* is beyond \+-1e\+09"):
        READERS[kind][0](path)


@pytest.mark.parametrize("text, match", [
    ("1e20 1 1.0 2.0\n", r"a\.txt:1: frame id 1e\+20 is beyond \+-2\*\*53"),
    ("0 -99999999999999999999 1.0 2.0\n", r"a\.txt:1: pedestrian id .* is beyond"),
])
def test_ids_beyond_exact_integers_are_a_data_error(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_sgan(_write(tmp_path / "a.txt", text))


def test_unreadable_csv_rows_are_data_errors(tmp_path):
    p = tmp_path / "v.csv"
    p.write_bytes(b'scenario,frame,id,x,y\nS,0,1,1.0,2.0\n"S,1,1\r,1.0,2.0\n')
    with pytest.raises(DataError, match=r"v\.csv:3"):
        read_vehicle_csv(p)


def test_detect_kind_on_things_that_are_not_files(tmp_path):
    with pytest.raises(DataError, match="not a regular file"):
        detect_kind("/dev/null")
    with pytest.raises(DataError, match=r"no \*\.txt"):
        detect_kind(tmp_path)


# ---------------------------------------------------------------------------------------------
# NGSIM urban-arterial vehicle CSVs (issue 9)
# ---------------------------------------------------------------------------------------------
def _vehicle_rows(n_veh=3, steps=45, scen="S", offset=0):
    return [f"{scen},{t + offset},{v + 1},{t * 1.1 + v:.3f},{-t * 0.5:.3f}\n"
            for t in range(steps) for v in range(n_veh)]


def test_vehicle_windows_follow_the_us101_rule_exactly(tmp_path):
    """The same rows as a US-101 CSV and as a vehicle CSV give the same windows (one code path)."""
    rows = _vehicle_rows() + _vehicle_rows(n_veh=1, scen="T") + _vehicle_rows(n_veh=4, steps=52, scen="U", offset=3)
    random.Random(1).shuffle(rows)
    veh = _write(tmp_path / "v.csv", "scenario,frame,id,x,y\n" + "".join(rows))
    us = _write(tmp_path / "u.csv", "scenario,time_step,obstacle_id,x_m,y_m\n" + "".join(rows))
    w, ref = vehicle_windows(veh), us101_windows(us, split="all")
    _check_windows(w)
    assert (w.t_in, w.t_out) == (15, 25)
    np.testing.assert_array_equal(w.obs, ref.obs)
    np.testing.assert_array_equal(w.fut, ref.fut)
    np.testing.assert_array_equal(w.track, ref.track)
    np.testing.assert_array_equal(w.scene_frame, ref.scene_frame)
    assert ref.scene_source == ("S", "S", "U", "U", "U") and w.scene_source == (str(veh),) * 5
    # windows start at each scenario's first frame (U: 3), every 5; T has one vehicle
    assert list(w.scene_frame) == [0, 5, 3, 8, 13] and list(w.scene_sizes()) == [3, 3, 4, 4, 4]


def test_vehicle_folder_reading_and_dispatch(tmp_path):
    d = tmp_path / "lankershim"
    d.mkdir()
    _write(d / "b.csv", "scenario,frame,id,x,y\n" + "".join(_vehicle_rows(scen="b")))
    _write(d / "a.csv", "\ufeffscenario,frame,id,x,y\n" + "".join(_vehicle_rows(n_veh=2, steps=40, scen="a")))
    assert detect_kind(d) == detect_kind(d / "a.csv") == "vehicle"
    assert default_domain(d).name == "vehicle"
    w = load_windows(d, "us101")
    assert w.scene_source == (str(d / "a.csv"), str(d / "b.csv"), str(d / "b.csv"))
    assert w.n_samples == 2 + 3 + 3
    assert load_windows(d).n_samples == w.n_samples  # the 'vehicle' domain: 15 -> 25 at 10 Hz
    with pytest.raises(DataError, match=r"10 Hz in m; 'zara1' expects 2.5 Hz"):
        load_windows(d, "zara1")
    assert load_windows(d, "zara1", check=False).t_in == 8
    _write(d / "c.txt", "0 1 2 3\n")
    with pytest.raises(DataError, match=r"both \*\.txt and \*\.csv"):
        detect_kind(d)
    e = tmp_path / "us"
    e.mkdir()
    _write(e / "x.csv", HEADER + "".join(_us_rows()))
    with pytest.raises(DataError, match="a folder of CSV files must hold a vehicle CSV"):
        detect_kind(e)


@pytest.mark.parametrize("text, match", [
    ("scenario,frame,x,y\nS,0,1,2\n", r"v\.csv:1: missing column\(s\) id"),
    ("scenario,frame,id,x,y\nS,0,1,1.0,2.0\nS,3,2,1,1\nS,0,1,1.0,2.5\n", r"v\.csv:4: duplicate row for scenario S, "
                                                                         r"id 1, frame 0 \(also line 2\)"),
    ("scenario,frame,id,x,y\nS,0.5,1,1.0,2.0\n", r"v\.csv:2: frame 0\.5 is not an integer"),
    ("scenario,frame,id,x,y\nS,0,1.5,1.0,2.0\n", r"v\.csv:2: id 1\.5 is not an integer"),
    ("scenario,frame,id,x,y\nS,0,1,nan,2.0\n", r"v\.csv:2: non-finite"),
    ("scenario,frame,id,x,y\nS,0,1,one,2.0\n", r"v\.csv:2: expected numbers in id, frame, x, y"),
    ("scenario,frame,id,x,y\nS,0,1\n", r"v\.csv:2: expected 5 fields, got 3"),
    ("scenario,frame,id,x,y\n,0,1,1,1\n", r"v\.csv:2: empty scenario name"),
    ("", "empty file"),
])
def test_vehicle_csv_errors(tmp_path, text, match):
    with pytest.raises(DataError, match=match):
        read_vehicle_csv(_write(tmp_path / "v.csv", text))


def test_shared_vehicle_sets(shared):
    """The real files: every window follows the rule (checked against a plain loop on one scene)."""
    base = shared / "data" / "extra" / "vehicle"
    if not base.is_dir():
        pytest.skip("no ../shared/data/extra/vehicle")
    for name in ("lankershim", "peachtree"):
        w = load_windows(base / name)
        _check_windows(w)
        assert w.n_samples > 500 and w.scene_sizes().min() >= 2 and np.all(w.scene_frame % 5 == 0)
        assert len(set(w.scene_source)) == len(list((base / name).glob("*.csv")))
    f = base / "peachtree" / "peachtree_01.csv"
    rows = np.genfromtxt(f, delimiter=",", skip_header=1, usecols=(1, 2, 3, 4))
    present = {}
    for frame, vid, x, y in rows:
        present.setdefault(int(vid), {})[int(frame)] = (x, y)
    expect = []
    for start in range(0, int(rows[:, 0].max()) + 1, 5):
        kept = [v for v in sorted(present) if all(start + k in present[v] for k in range(40))]
        if len(kept) >= 2:
            expect.append((start, kept))
    w = vehicle_windows(f)
    assert [(sc.first_frame, list(sc.track)) for sc in w.scenes()] == expect
    sc = w.get_scene(0)
    v = int(sc.track[0])
    np.testing.assert_allclose(sc.obs[0], [present[v][sc.first_frame + k] for k in range(15)], rtol=1e-6)
