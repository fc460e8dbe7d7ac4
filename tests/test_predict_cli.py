"""`pishgu-edge predict`: tracker output -> streaming predictor -> CSV (and PNG)."""
import csv
import io
from collections import defaultdict

import numpy as np
import pytest

from pishgu_edge.cli import main
from pishgu_edge.formats import detect_kind
from pishgu_edge.predictor import Predictor
from pishgu_edge.replay import auto_frame_step


@pytest.fixture(scope="module")
def zara1():
    return Predictor("zara1-paper")


@pytest.fixture(scope="module")
def virat():
    return Predictor("virat-paper")


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return rows


def _blocks(rows):
    """{(time, frame): {track_id: (steps (T,), xy (T, 2), observed)}} from CSV rows."""
    out = defaultdict(dict)
    acc = defaultdict(list)
    for r in rows:
        acc[(float(r["time"]), int(r["frame"]), int(r["track_id"]))].append(r)
    for (t, f, tid), rs in acc.items():
        steps = np.array([int(r["step"]) for r in rs])
        xy = np.array([[float(r["x"]), float(r["y"])] for r in rs])
        t_pred = np.array([float(r["t_pred"]) for r in rs])
        out[(t, f)][tid] = (steps, xy, int(rs[0]["observed"]), t_pred)
    return dict(out)


def _sgan_tracks():
    """Three pedestrians, frame ids 0..190 step 10 (2.5 FPS); the third appears at frame 40."""
    tracks = {}
    k = np.arange(20)
    tracks[1] = (k, np.c_[1.0 + 0.40 * k, 2.0 + 0.3 * np.sin(k / 3.0)])
    tracks[2] = (k, np.c_[9.0 - 0.35 * k, 5.0 + 0.02 * k ** 1.5])
    k3 = np.arange(4, 20)
    tracks[7] = (k3, np.c_[3.0 + 0.1 * k3, 8.0 - 0.3 * k3])
    return {tid: (ks, np.round(xy, 2)) for tid, (ks, xy) in tracks.items()}  # exact in m and in cm


def _write_sgan(path, tracks, scale=1.0):
    lines = []
    for fi in range(20):
        for tid, (ks, xy) in tracks.items():
            hit = np.flatnonzero(ks == fi)
            if hit.size:
                x, y = xy[hit[0]] * scale
                lines.append(f"{fi * 10}\t{tid}\t{x:.4f}\t{y:.4f}\n")
    path.write_text("".join(lines))
    return path


def _expected_sgan(predictor, tracks, fi):
    """Predictions at frame index fi: every track with the 8 frames fi-7..fi, one graph."""
    ids, windows = [], []
    for tid, (ks, xy) in sorted(tracks.items()):
        sel = np.isin(ks, np.arange(fi - 7, fi + 1))
        if sel.sum() == 8:
            ids.append(tid)
            windows.append(np.round(xy[sel], 4))
    return ids, predictor.predict(np.array(windows, np.float32))


def test_sgan_streaming_equals_batch(tmp_path, zara1, capsys):
    tracks = _sgan_tracks()
    src = _write_sgan(tmp_path / "toy.txt", tracks)
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sgan" in text and "frame ids step by 10 at 2.5 FPS" in text
    rows = _read_csv(out)
    assert list(rows[0]) == ["time", "frame", "track_id", "step", "t_pred", "x", "y", "observed"]
    blocks = _blocks(rows)
    assert sorted(f for _, f in blocks) == [fi * 10 for fi in range(7, 20)]
    for (t, f), got in blocks.items():
        fi = f // 10
        assert t == pytest.approx(f / 25.0)
        ids, want = _expected_sgan(zara1, tracks, fi)
        assert sorted(got) == ids  # track 7 joins the graph once it has 8 samples (frame 110)
        for i, tid in enumerate(ids):
            steps, xy, observed, t_pred = got[tid]
            assert list(steps) == list(range(1, 13)) and observed == 8
            np.testing.assert_allclose(t_pred, t + np.arange(1, 13) / 2.5, atol=1e-6)
            np.testing.assert_allclose(xy, want[i], atol=6e-5)


def test_sgan_scale_every_start_stop(tmp_path, capsys):
    tracks = _sgan_tracks()
    m = _write_sgan(tmp_path / "m.txt", tracks)
    cm = _write_sgan(tmp_path / "cm.txt", tracks, scale=100.0)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(m), "--out", str(a), "--every", "3"]) == 0
    assert main(["predict", "--model", "zara1-paper", "--input", str(cm), "--out", str(b), "--every", "3",
                 "--scale", "0.01"]) == 0
    ba, bb = _blocks(_read_csv(a)), _blocks(_read_csv(b))
    # grid index from the first frame: a multiple of 3 -> frames 90, 120, 150, 180
    assert sorted(f for _, f in ba) == [90, 120, 150, 180] == sorted(f for _, f in bb)
    for key in ba:
        for tid in ba[key]:
            np.testing.assert_allclose(bb[key][tid][1], ba[key][tid][1] * 100.0, atol=0.02)
    # --start/--stop in seconds (frame / 25): frames 40..160; the origin moves to frame 40
    c = tmp_path / "c.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(m), "--out", str(c),
                 "--start", "1.6", "--stop", "6.4"]) == 0
    bc = _blocks(_read_csv(c))
    assert sorted(f for _, f in bc) == list(range(110, 170, 10))
    assert all(sorted(v) == [1, 2, 7] for v in bc.values())
    capsys.readouterr()


def test_min_history_pads(tmp_path):
    src = _write_sgan(tmp_path / "toy.txt", _sgan_tracks())
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out),
                 "--min-history", "2", "--pad", "repeat"]) == 0
    blocks = _blocks(_read_csv(out))
    first = min(blocks)
    assert first[1] == 10 and {tid: v[2] for tid, v in blocks[first].items()} == {1: 2, 2: 2}
    assert blocks[(2.8, 70)][1][2] == 8 and blocks[(2.8, 70)][7][2] == 4


def _mot_lines(n_frames=120, boxes=None):
    boxes = boxes or {3: (100.0, 200.0, 2.0, 0.5, 40.0, 90.0), 5: (600.0, 150.0, -1.5, 1.0, 30.0, 70.0)}
    lines = []
    for f in range(1, n_frames + 1):
        for tid, (l0, t0, vx, vy, w, h) in boxes.items():
            lines.append(f"{f},{tid},{l0 + vx * f:.2f},{t0 + vy * f:.2f},{w:.2f},{h:.2f},0.9,-1,-1,-1\n")
    return "".join(lines), boxes


@pytest.mark.parametrize("anchor", ["bottom", "center"])
def test_mot_resampled_by_time(tmp_path, virat, anchor, capsys):
    text, boxes = _mot_lines()
    src = tmp_path / "mot.txt"
    src.write_text(text)
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "virat-paper", "--input", str(src), "--out", str(out),
                 "--anchor", anchor]) == 0
    assert "(mot, frame ids step by 1 at 30 FPS" in capsys.readouterr().out
    blocks = _blocks(_read_csv(out))
    # 30 FPS input, 2.5 Hz model: a grid point every 12 frames from frame 1; 8 samples at frame 85
    assert sorted(f for _, f in blocks) == [85, 97, 109]
    for (t, f), got in blocks.items():
        assert t == pytest.approx(f / 30.0)
        grid = f - 12 * np.arange(7, -1, -1)
        windows = []
        for tid in sorted(boxes):
            l0, t0, vx, vy, w, h = boxes[tid]
            left, top = np.round(l0 + vx * grid, 2), np.round(t0 + vy * grid, 2)
            windows.append(np.c_[left + w / 2, top + (h if anchor == "bottom" else h / 2)])
        want = virat.predict(np.array(windows, np.float32))
        assert sorted(got) == sorted(boxes)
        for i, tid in enumerate(sorted(boxes)):
            np.testing.assert_allclose(got[tid][1], want[i], atol=1e-3)


def test_mot_fps_in_and_emit_frame(tmp_path, capsys):
    text, _ = _mot_lines()
    src = tmp_path / "mot.txt"
    src.write_text(text)
    out = tmp_path / "p.csv"
    # at 15 FPS a grid point every 6 frames: first prediction at frame 1 + 7 * 6 = 43
    assert main(["predict", "--model", "virat-paper", "--input", str(src), "--out", str(out),
                 "--fps-in", "15"]) == 0
    frames = sorted({f for _, f in _blocks(_read_csv(out))})
    assert frames[0] == 43 and np.all(np.diff(frames) == 6) and frames[-1] == 115
    # --emit frame: the current prediction at every input frame from 85 on (repeated between steps)
    assert main(["predict", "--model", "virat-paper", "--input", str(src), "--out", str(out),
                 "--emit", "frame"]) == 0
    blocks = _blocks(_read_csv(out))
    assert sorted(f for _, f in blocks) == list(range(85, 121))
    by_time = defaultdict(list)
    for (t, _f), v in blocks.items():
        by_time[t].append(v)
    assert len(by_time) == 3
    for vs in by_time.values():
        for v in vs[1:]:
            np.testing.assert_array_equal(v[3][1], vs[0][3][1])
    # --emit frame --every 10: input frames 1, 11, 21, ... that have a prediction
    assert main(["predict", "--model", "virat-paper", "--input", str(src), "--out", str(out),
                 "--emit", "frame", "--every", "10"]) == 0
    assert sorted(f for _, f in _blocks(_read_csv(out))) == [91, 101, 111]
    capsys.readouterr()


def test_stdout_and_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    text, _ = _mot_lines()
    src = tmp_path / "mot.txt"
    src.write_text(text)
    png = tmp_path / "p.png"
    assert main(["predict", "--model", "virat-paper", "--input", str(src), "--out", "-", "--plot", str(png)]) == 0
    cap = capsys.readouterr()
    rows = list(csv.DictReader(io.StringIO(cap.out)))
    assert len(rows) == 3 * 2 * 12
    assert "wrote 72 rows (3 predictions)" in cap.err and "plot written" in cap.err
    assert png.stat().st_size > 5000


def test_nothing_to_predict(tmp_path, capsys):
    src = tmp_path / "short.txt"
    src.write_text("0 1 1.0 2.0\n10 1 1.1 2.0\n")
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out)]) == 0
    assert out.read_text() == "time,frame,track_id,step,t_pred,x,y,observed\n"
    assert "nothing predicted" in capsys.readouterr().out


def test_format_helpers(tmp_path):
    assert auto_frame_step(np.array([780, 790, 790, 800, 860, 870])) == 10
    assert auto_frame_step(np.array([5, 5])) == 1
    (tmp_path / "a").write_text("\n1,2,3,4,5,6,1,-1,-1,-1\n")
    (tmp_path / "b").write_text("0\t1\t2.5\t3.5\n")
    assert detect_kind(tmp_path / "a") == "mot" and detect_kind(tmp_path / "b") == "sgan"


@pytest.mark.parametrize("content, extra, match", [
    (None, [], "no such file"),
    ("", [], "empty file"),
    ("hello world\n", [], "unknown format"),
    ("1,-1,10,10,5,5,0.9\n", [], "id -1 marks untracked"),
    ("1,2,10,10,5,5\n1,2,11,10,5,5\n", [], "appears twice in frame 1"),
    ("0 1 1.0 2.0\n10 1 abc 2.0\n", [], "toy.txt:2: expected numbers"),
    ("0 1 1.0 2.0\n", ["--format", "mot"], "expected at least 6 comma-separated"),
    ("0 1 1.0 2.0\n", ["--start", "5", "--stop", "1"], "--start 5 is after --stop 1"),
    ("0 1 1.0 2.0\n", ["--start", "5"], "no rows between"),
    ("0 1 1.0 2.0\n", ["--min-history", "9"], "exceeds the model's T_in = 8"),
    ("0 1 1.0 2.0\n", ["--model", "nope"], "unknown model 'nope'"),
    ("0 1 1.0 2.0\n", ["--out", "/nonexistent/dir/p.csv"], "cannot write CSV"),
])
def test_errors(tmp_path, capsys, content, extra, match):
    src = tmp_path / "toy.txt"
    if content is not None:
        src.write_text(content)
    argv = ["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv")]
    if "--model" in extra:
        argv[2] = extra[extra.index("--model") + 1]
        extra = [e for e in extra if e not in ("--model", argv[2])]
    if "--out" in extra:
        argv[-1] = extra[-1]
        extra = []
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("pishgu-edge predict: error:") and match in err


def test_pixels_into_metres_model_names_frame(tmp_path, capsys):
    text, _ = _mot_lines(boxes={1: (100.0, 100.0, 60.0, 0.0, 40, 90), 2: (900.0, 300.0, -50.0, 5.0, 40, 90)})
    src = tmp_path / "mot.txt"
    src.write_text(text)
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    # the stream's gate restarts both tracks at the second model step (frame 13 at 30 FPS) and calls it a
    # units error when they are too fast again at the third (frame 25), long before a window is full (85)
    assert "frame 25" in err and "median speed" in err and "wrong units" in err and "--max-speed" in err


@pytest.mark.parametrize("argv", [["--every", "0"], ["--fps-in", "-3"], ["--frame-step", "x"], ["--format", "csv"]])
def test_bad_options_exit_2(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(["predict", "--model", "zara1-paper", "--input", "x", "--out", "y"] + argv)
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_plot_without_matplotlib(tmp_path, no_matplotlib, capsys):
    src = _write_sgan(tmp_path / "toy.txt", _sgan_tracks())
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv"),
                 "--plot", str(tmp_path / "p.png")]) == 2
    assert "pip install matplotlib" in capsys.readouterr().err


def test_real_zara1_sequence(shared, tmp_path, zara1, capsys):
    """A real ETH/UCY file: every emitted graph is the batch prediction of the tracks seen in all of
    the last 8 frames (zara1 has no gap inside a track in 80-100 s)."""
    src = shared / "data" / "eth_ucy" / "zara1" / "test" / "crowds_zara01.txt"
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--format", "sgan",
                 "--start", "80", "--stop", "100", "--out", str(out)]) == 0
    capsys.readouterr()
    data = np.loadtxt(src)
    blocks = _blocks(_read_csv(out))
    assert len(blocks) >= 20
    for (_t, f), got in blocks.items():
        frames = f - 10 * np.arange(7, -1, -1)
        assert frames[0] >= 2000  # the window starts inside --start 80 s (frame 2000)
        ids, windows = [], []
        for tid in np.unique(data[:, 1]).astype(int):
            rows = data[(data[:, 1] == tid) & np.isin(data[:, 0], frames)]
            if len(rows) == 8:
                ids.append(tid)
                windows.append(rows[np.argsort(rows[:, 0]), 2:4])
        assert sorted(got) == ids
        want = zara1.predict(np.array(windows, np.float32))
        for i, tid in enumerate(ids):
            np.testing.assert_allclose(got[tid][1], want[i], atol=6e-5)


# ------------------------------------------------------------------ issue 10
def _pets_file(path, bad_track=False):
    """Social-GAN layout, PETS-style: every track steps by 2 frame ids, tracks start on odd and even frames."""
    lines = []
    for k in range(14):
        lines.append(f"{2 * k}\t1\t{0.5 * k:.2f}\t0.00\n")
        lines.append(f"{2 * k + 1}\t2\t0.00\t{0.45 * k + 0.225:.3f}\n")
        if bad_track and k < 6:
            lines.append(f"{3 * k}\t3\t4.00\t{0.4 * k:.2f}\n")
    path.write_text("".join(sorted(lines, key=lambda s: int(s.split()[0]))))
    return path


def test_frame_step_auto_from_each_tracks_own_steps(tmp_path, zara1, capsys):
    """Before: the distinct frame ids differ by 1, so auto picked 1 and ran at half speed."""
    frames = np.r_[np.arange(0, 28, 2), np.arange(1, 28, 2)]
    tracks = np.r_[np.ones(14), np.full(14, 2)]
    assert auto_frame_step(frames, tracks) == 2 and auto_frame_step(frames) == 1
    src, out = _pets_file(tmp_path / "pets.txt"), tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out)]) == 0
    assert "frame ids step by 2 at 2.5 FPS" in capsys.readouterr().out
    blocks = _blocks(_read_csv(out))
    first = min(blocks)
    assert first == (pytest.approx(14 / 5.0), 14)  # track 1's 8th sample: frame 14 = 2.8 s
    assert sorted(blocks[first]) == [1]  # track 2 is half a step behind (frame 15 = 3.0 s): not yet
    x = np.array([[0.5 * k, 0.0] for k in range(8)], np.float32)
    np.testing.assert_allclose(blocks[first][1][1], zara1.predict(x[None])[0], atol=1e-4)


def test_frame_step_auto_refuses_tracks_that_disagree(tmp_path, capsys):
    src = _pets_file(tmp_path / "pets.txt", bad_track=True)
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "pets.txt: --frame-step auto: track 3 steps by 3 frame ids (frame 0 -> 3), no multiple of 2" in err
    assert "give --frame-step" in err
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv"),
                 "--frame-step", "1"]) == 0


def test_frame_step_auto_keeps_gappy_tracks():
    frames = np.array([0, 10, 20, 40, 50, 0, 20, 100, 110])
    tracks = np.array([1, 1, 1, 1, 1, 2, 2, 3, 3])
    assert auto_frame_step(frames, tracks) == 10  # track 2 has a gap only: a multiple


def _camera():
    """A perspective camera 6 m up, tilted 35 degrees down, 800 px focal length: the ground -> image
    homography K [r1 r2 t] and its inverse (image -> ground)."""
    tilt = np.deg2rad(35.0)
    k = np.array([[800.0, 0, 640], [0, 800.0, 360], [0, 0, 1]])
    # camera axes in world coordinates (world: x right, y forward on the ground, z up)
    right, down = np.array([1.0, 0, 0]), np.array([0, -np.sin(tilt), -np.cos(tilt)])
    forward = np.cross(right, down)
    r = np.vstack([right, down, forward])
    centre = np.array([0.0, 0.0, 6.0])
    t = -r @ centre
    ground_to_image = k @ np.c_[r[:, 0], r[:, 1], t]
    return np.linalg.inv(ground_to_image), ground_to_image


def test_homography_turns_pixels_into_ground_metres(tmp_path, zara1, capsys):
    """MOT boxes from a perspective camera: with --homography the stream sees the walkers' true ground
    paths (metres), so the predictions are the model's on those paths."""
    image_to_ground, ground_to_image = _camera()
    h_file = tmp_path / "H.txt"
    h_file.write_text("# image -> ground\n" + "\n".join(", ".join(f"{v:.12g}" for v in row) for row in image_to_ground))
    paths = {1: lambda k: (-2.0 + 0.5 * k, 8.0 + 0.1 * k), 2: lambda k: (3.0, 20.0 - 0.45 * k)}
    lines = []
    for k in range(12):
        for tid, at in paths.items():
            g = ground_to_image @ np.array([*at(k), 1.0])
            u, v = g[:2] / g[2]
            lines.append(f"{k + 1},{tid},{u - 10:.6f},{v - 40:.6f},20,40,1,-1,-1,-1\n")  # bottom centre = (u, v)
    src = tmp_path / "mot.txt"
    src.write_text("".join(lines))
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out), "--fps-in", "2.5",
                 "--homography", str(h_file)]) == 0
    capsys.readouterr()
    blocks = _blocks(_read_csv(out))
    (t, f), got = min(blocks.items())
    assert f == 8 and sorted(got) == [1, 2]
    windows = np.array([[paths[tid](k) for k in range(8)] for tid in (1, 2)], np.float32)
    want = zara1.predict(windows)
    for i, tid in enumerate((1, 2)):
        np.testing.assert_allclose(got[tid][1], want[i], atol=2e-3)
    # a box beyond the horizon: a DataError at its line
    src.write_text("".join(lines) + "13,1,600,-900,20,40,1,-1,-1,-1\n")
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out), "--fps-in", "2.5",
                 "--homography", str(h_file)]) == 2
    assert f"mot.txt:{len(lines) + 1}: image point" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out), "--homography",
              str(h_file), "--scale", "0.1"])
    capsys.readouterr()


@pytest.mark.parametrize("content", [b"0 1 1.0 2.0\n10 1 1.5 \xe9\n", b"1,3,10,20,4,8\n2,3,1\xff,20,4,8\n"])
def test_non_utf8_bytes_are_a_clear_error(tmp_path, capsys, content):
    src = tmp_path / "bytes.txt"
    src.write_bytes(content)
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pishgu-edge predict: error:") and "bytes.txt:2: byte 0x" in err and "Traceback" not in err


def test_max_speed_option_and_restart_note(tmp_path, capsys):
    text, _ = _mot_lines(boxes={1: (100.0, 100.0, 60.0, 0.0, 40, 90), 2: (900.0, 300.0, -50.0, 5.0, 40, 90)})
    src = tmp_path / "mot.txt"
    src.write_text(text)
    out = tmp_path / "p.csv"
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out), "--max-speed",
                 "inf"]) == 0
    assert "wrote 72 rows" in capsys.readouterr().out
    # a one-off jump of one of three tracks: restarted, noted, the others predicted
    tracks = _sgan_tracks()
    tracks[2] = (tracks[2][0], tracks[2][1] + np.where(tracks[2][0][:, None] >= 12, 800.0, 0.0))
    src = _write_sgan(tmp_path / "jump.txt", tracks)
    assert main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out)]) == 0
    assert "note: 1 track restart(s)" in capsys.readouterr().out
    blocks = _blocks(_read_csv(out))
    assert all(1 in v for (t, f), v in blocks.items() if f >= 70)
    for bad in ("0", "-3", "nan", "fast"):
        with pytest.raises(SystemExit):
            main(["predict", "--model", "zara1-paper", "--input", str(src), "--out", str(out), "--max-speed", bad])
        assert "--max-speed: expected a positive number or 'inf'" in capsys.readouterr().err
