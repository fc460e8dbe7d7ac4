"""Property tests (issue 10): whatever bytes or detections come in, only project errors come out.

* random byte strings and random valid-looking files into every reader, the format sniffer, the
  window builders, the homography reader and the two commands' input paths;
* random detection sequences with jumps, id switches, occlusions and bad updates into the stream,
  with and without re-timing: only PishguError subclasses, the state unchanged on rejection, and no
  window the model sees moves faster than the stream's bound.
"""
import atexit
import functools
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pishgu_edge.checks import COORD_LIMIT
from pishgu_edge.datasets import load_windows, sgan_windows, us101_windows, vehicle_windows, windows_from_rows
from pishgu_edge.errors import InputError, ModelError, PishguError
from pishgu_edge.formats import detect_kind
from pishgu_edge.geometry import Homography
from pishgu_edge.readers import read_mot, read_sgan, read_us101, read_vehicle_csv
from pishgu_edge.replay import read_tracks, time_map
from pishgu_edge.tracks import StreamResult, TrackStream

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

READERS = {
    "read_sgan": read_sgan, "read_mot": read_mot, "read_mot_center": functools.partial(read_mot, anchor="center"),
    "read_us101": read_us101, "read_vehicle_csv": read_vehicle_csv, "detect_kind": detect_kind,
    "load_windows": load_windows, "load_windows_unchecked_zara1": functools.partial(load_windows, domain="zara1",
                                                                                      check=False),
    "load_windows_us101": functools.partial(load_windows, domain="us101", split="all"),
    "sgan_windows": sgan_windows, "vehicle_windows": vehicle_windows,
    "us101_windows": functools.partial(us101_windows, split="all"),
    "homography": Homography.from_file, "read_tracks": read_tracks,
}

_DIR = Path(tempfile.mkdtemp(prefix="pishgu-fuzz-"))
atexit.register(shutil.rmtree, _DIR, True)


def _feed(content: bytes, name: str = "f.txt"):
    """Every reader on ``content``: returns {reader: result} of those that accepted it."""
    path = _DIR / name
    path.write_bytes(content)
    accepted = {}
    for label, reader in READERS.items():
        try:
            accepted[label] = reader(path)
        except PishguError:
            continue
        except Exception as exc:  # pragma: no cover - the failure this test exists for
            raise AssertionError(f"{label} raised {type(exc).__name__}: {exc!r} on {content[:200]!r}") from exc
    return accepted


def _check_rows(rows):
    assert np.isfinite(rows.xy).all() and (np.abs(rows.xy) <= COORD_LIMIT).all()
    assert rows.frame.dtype == np.int64 and len(rows.line) == len(rows.xy)


@FUZZ
@given(content=st.binary(max_size=600))
def test_random_bytes_give_only_project_errors(content):
    accepted = _feed(content)
    for label in ("read_sgan", "read_mot"):
        if label in accepted:
            _check_rows(accepted[label])


# ------------------------------------------------------------------ valid-looking files
NUMBER = st.one_of(
    st.integers(-3, 50).map(str), st.integers(-(2 ** 70), 2 ** 70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["1e30", "-1e400", "nan", "inf", "-0.0", "1e-320", "1_000", " 7 ", "0x10", "1.5", "2.0", "",
                     "9007199254740993", "1e20"]),
)
TOKEN = st.one_of(NUMBER, NUMBER, NUMBER, st.sampled_from(["S", "car", "x", '"q"', '"a,b"', "\x00", "é", "\u00a0"]))
HEADERS = st.sampled_from([
    None, None, "scenario,obstacle_id,time_step,x_m,y_m", "scenario,frame,id,x,y", "id,y,x,frame,scenario,extra",
    "scenario,obstacle_id,type,length_m,width_m,time_step,x_m,y_m,orientation_rad,velocity_mps,accel_mps2",
    "scenario,frame,id", "frame id x y"])


@st.composite
def looking_valid(draw):
    header = draw(HEADERS)
    sep = draw(st.sampled_from([",", " ", "\t", ", ", ";", ",,"]))
    width = draw(st.sampled_from([4, 5, 6, 10, draw(st.integers(0, 12))]))
    lines = [] if header is None else [header]
    scenario = draw(st.sampled_from(["S", "T", ""]))
    for _ in range(draw(st.integers(0, 30))):
        if draw(st.integers(0, 9)) == 0:
            lines.append(draw(st.sampled_from(["", "   ", "#", sep * 3])))
            continue
        fields = [draw(TOKEN) for _ in range(width)]
        if header is not None and header.startswith("scenario") and fields:
            fields[0] = scenario
        lines.append(sep.join(fields))
    ending = draw(st.sampled_from(["\n", "\r\n", "\n", "\r"]))
    raw = (ending.join(lines) + (ending if draw(st.booleans()) else "")).encode("utf-8", errors="surrogatepass")
    if draw(st.booleans()):
        raw = b"\xef\xbb\xbf" + raw
    if raw and draw(st.integers(0, 4)) == 0:  # one byte that is not UTF-8
        at = draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\x80", b"\xed\xa0\x80"])) + raw[at:]
    return raw


@st.composite
def plausible_tracks(draw):
    """Real-looking Social-GAN or MOT text, sometimes with one absurd or broken row."""
    fmt = draw(st.sampled_from(["sgan", "mot", "vehicle"]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    n, frames = draw(st.integers(1, 4)), draw(st.integers(1, 45))
    step = draw(st.sampled_from([1, 2, 10]))
    lines = ["scenario,frame,id,x,y"] if fmt == "vehicle" else []
    for f in range(frames):
        for i in range(n):
            if rng.random() < 0.1:
                continue
            x, y = rng.normal(0, 20, 2)
            frame = f * step + (i % 2 if step == 2 else 0)
            if fmt == "sgan":
                lines.append(f"{frame}\t{i}\t{x:.3f}\t{y:.3f}")
            elif fmt == "mot":
                lines.append(f"{frame},{i},{x:.2f},{y:.2f},{abs(x):.1f},{abs(y):.1f},1,-1,-1,-1")
            else:
                lines.append(f"S,{frame},{i},{x:.3f},{y:.3f}")
    if lines and draw(st.booleans()):
        at = draw(st.integers(0, len(lines) - 1))
        lines[at] = lines[at].replace("1", draw(st.sampled_from(["1e30", "nan", "x", "1.5", "", "-1"])), 1)
    return ("\n".join(lines) + "\n").encode()


def _pipeline(accepted):
    """What the commands do with rows that were accepted: windows, and predict's time map."""
    if "read_sgan" in accepted:
        rows = accepted["read_sgan"]
        _check_rows(rows)
        for t_in, t_out in ((8, 12), (2, 1)):
            try:
                windows_from_rows(rows, t_in, t_out)
            except PishguError:
                pass
    if "read_tracks" in accepted:
        rows, fmt = accepted["read_tracks"]
        try:
            time_map(fmt, rows, None, None)
            time_map(fmt, rows, None, "auto")
        except PishguError:
            pass


@FUZZ
@given(content=st.one_of(looking_valid(), plausible_tracks()))
def test_valid_looking_files_give_only_project_errors(content):
    _pipeline(_feed(content))
    _pipeline(_feed(content, "f.csv"))


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(content=st.one_of(looking_valid(), plausible_tracks()))
def test_commands_on_valid_looking_files_exit_cleanly(content, capsys):
    from pishgu_edge.cli import main

    path = _DIR / "cmd.txt"
    path.write_bytes(content)
    for argv in (["eval", "--baseline", "cv", "--data", str(path)],
                 ["predict", "--model", "zara1-paper", "--input", str(path), "--out", str(_DIR / "p.csv")]):
        assert main(argv) in (0, 2)
        err = capsys.readouterr().err
        assert "Traceback" not in err


def test_folders_of_random_files(tmp_path):
    rng = np.random.default_rng(0)
    for suffix in (".txt", ".csv"):
        d = tmp_path / suffix[1:]
        d.mkdir()
        for k in range(3):
            (d / f"{k}{suffix}").write_bytes(rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
        for label in ("detect_kind", "load_windows", "sgan_windows", "vehicle_windows"):
            try:
                READERS[label](d)
            except PishguError:
                pass


# ------------------------------------------------------------------ the stream
T_IN, T_OUT, FPS, MAX_SPEED = 8, 12, 2.5, 15.0


class MedianGuard:
    """A stand-in model that rejects frames the way Predictor does (median speed) and records the fastest
    step of every window it is given."""

    def __init__(self):
        self.fastest = 0.0

    def __call__(self, windows):
        w = np.asarray(windows, np.float64)
        step = np.sqrt(np.square(np.diff(w, axis=1)).sum(-1)).max() if w.shape[1] > 1 else 0.0
        self.fastest = max(self.fastest, float(step) / (1.0 + 1e-4) - 1e-3)
        travel = np.sqrt(np.square(w[:, -1] - w[:, 0]).sum(-1)) * FPS / (T_IN - 1)
        if np.median(travel) > MAX_SPEED:
            raise InputError("median speed")
        return w[:, -1:] + (w[:, -1:] - w[:, -2:-1]) * np.arange(1, T_OUT + 1)[None, :, None]


@st.composite
def scripts(draw):
    """A random camera feed: (dt, event, argument) steps over a few walking subjects."""
    steps = []
    for _ in range(draw(st.integers(5, 120))):
        dt = draw(st.sampled_from([1 / 30, 1 / 30, 1 / 30, 1 / 15, 0.1, 0.4, 0.9, 2.5]))
        event = draw(st.sampled_from(["walk"] * 6 + ["jump", "switch", "hide", "bad", "units"]))
        steps.append((dt, event, draw(st.integers(0, 5))))
    return steps


def _bad_update(stream, t, k):
    kind = k % 5
    if kind == 0:
        stream.update(t, {0: (math.nan, 0.0)})
    elif kind == 1:
        stream.update_arrays(t, [1, 1], np.zeros((2, 2)))
    elif kind == 2:
        stream.update(t - 100.0, {0: (0.0, 0.0)})
    elif kind == 3:
        stream.update(t, {0: (2 * COORD_LIMIT, 0.0)})
    else:
        stream.update(t, {0: (0.0, 0.0), 1: (1.0,)})


def _run_script(stream, script, seed):
    rng = np.random.default_rng(seed)
    n = 5
    pos = rng.normal(0, 10, (n, 2))
    vel = rng.normal(0, 1.0, (n, 2))
    ids = list(range(n))
    hidden = set()
    t = 0.0
    stream.update(t, {})  # "back in time" needs a previous timestamp
    for dt, event, arg in script:
        t += dt
        pos += vel * dt
        if event == "jump":
            pos[arg % n] += rng.normal(0, 800, 2)
        elif event == "switch":
            a, b = arg % n, (arg + 1) % n
            ids[a], ids[b] = ids[b], ids[a]
        elif event == "hide":
            hidden ^= {arg % n}
        if event == "bad":
            before = stream.snapshot()
            with pytest.raises(InputError):
                _bad_update(stream, t, arg)
            assert stream.snapshot() == before
            continue
        scale = 100.0 if event == "units" else 1.0  # a frame in centimetres
        det = {ids[i]: tuple(pos[i] * scale) for i in range(n) if i not in hidden}
        try:
            result = stream.update(t, det)
        except ModelError:  # accepted, no prediction: a units error (most tracks too fast) or the model refused
            continue
        except PishguError as exc:  # pragma: no cover - nothing else may be raised by valid detections
            raise AssertionError(f"valid detections rejected: {exc}") from exc
        assert isinstance(result, StreamResult)
        assert np.isfinite(result.positions).all() and result.positions.shape == (len(result), T_OUT, 2)
        assert set(result.restarted) <= set(det)
        if stream.retime:
            assert result.time == t and (result.age >= -1e-9).all()
        else:
            assert not result.coasting.any()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(script=scripts(), seed=st.integers(0, 2 ** 32 - 1), retime=st.booleans(),
       min_history=st.integers(1, T_IN), max_gap=st.sampled_from([0.5, 1.2, 3.0]))
def test_stream_with_jumps_and_id_switches(script, seed, retime, min_history, max_gap):
    model = MedianGuard()
    stream = TrackStream(model, T_IN, T_OUT, FPS, max_speed=MAX_SPEED, retime=retime, min_history=min_history,
                         max_gap=max_gap)
    _run_script(stream, script, seed)
    assert model.fastest <= MAX_SPEED / FPS  # no jump ever entered a window


@pytest.fixture(scope="module")
def zara1():
    from pishgu_edge import Predictor

    return Predictor("zara1")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                HealthCheck.function_scoped_fixture])
@given(script=scripts(), seed=st.integers(0, 2 ** 32 - 1), retime=st.booleans())
def test_real_model_stream_with_jumps_and_id_switches(zara1, script, seed, retime):
    _run_script(zara1.stream(retime=retime, max_gap=1.2), script, seed)
