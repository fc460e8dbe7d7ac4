"""The torch-free runtime: bundled models, the mapping form, n = 0 / 1, and every bad input."""
import subprocess
import sys
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pishgu_edge import InputError, ModelError, PishguError, Predictor, list_models
from pishgu_edge.registry import bundled_models, default_model

PAPER = ("eth-paper", "hotel-paper", "univ-paper", "zara1-paper", "zara2-paper", "virat-paper", "ngsim-paper")


def _walk(n, t, seed=0, speed=0.4):
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 5, (n, 1, 2)) + np.cumsum(rng.normal(0, speed, (n, t, 2)), 1)).astype(np.float32)


@pytest.fixture(scope="module")
def zara():
    return Predictor("zara1-paper")


def test_import_leaves_torch_unimported():
    code = "import sys, pishgu_edge; pishgu_edge.Predictor('eth-paper'); print('torch' in sys.modules, " \
           "'export' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_bundled_models_and_specs():
    models = bundled_models()
    assert set(PAPER) <= set(models)
    specs = list_models()
    assert specs["ngsim-paper"].t_in == 15 and specs["ngsim-paper"].t_out == 25 and specs["ngsim-paper"].fps == 10
    assert specs["ngsim-paper"].parameters == 132_759 and specs["eth-paper"].parameters == 107_905
    for name in PAPER:
        spec = specs[name]
        assert spec.licence.startswith("Apache-2.0") and "Pishgu authors" in spec.source
        assert spec.domain == name.replace("-paper", "")
    for domain in ("ngsim", "virat", "eth", "hotel", "univ", "zara1", "zara2"):
        assert Predictor(domain).spec.name == default_model(domain)


@pytest.mark.parametrize("n", [0, 1, 2, 158])
def test_shapes_for_any_n(zara, n):
    x = _walk(n, 8)
    future = zara.predict(x)
    assert future.shape == (n, 12, 2) and future.dtype == np.float32 and np.isfinite(future).all()


def test_single_subject_and_mapping_agree(zara):
    x = _walk(3, 8)
    batch = zara.predict(x)
    by_id = zara.predict({"a": x[0], 7: x[1].tolist(), ("b", 2): x[2].astype(np.float64)})
    assert list(by_id) == ["a", 7, ("b", 2)]
    for i, key in enumerate(by_id):
        assert np.allclose(by_id[key], batch[i], atol=1e-5)
    assert zara.predict({}) == {}
    alone = zara.predict(x[:1])
    assert not np.allclose(alone, batch[:1], atol=1e-6)  # neighbours matter


def test_caller_arrays_are_untouched(zara):
    x = _walk(4, 8).astype(np.float64)
    before = x.copy()
    zara.predict(x)
    assert np.array_equal(x, before) and x.dtype == np.float64


@pytest.mark.parametrize("bad,match", [
    (np.full((2, 8, 2), np.nan, np.float32), "NaN"),
    (np.where(np.arange(32).reshape(2, 8, 2) == 5, np.inf, 1.0), r"NaN/inf.*\[0\]"),
    (np.full((2, 8, 2), 1e39), "NaN/inf"),  # finite in float64, not in float32
    (np.zeros((8, 2)), r"shape \(8, 2\); expected \(n, 8, 2\)"),
    (np.zeros((2, 7, 2)), r"expected \(n, 8, 2\)"),
    (np.zeros((2, 8, 3)), r"expected \(n, 8, 2\)"),
    (np.zeros((1, 2, 8, 2)), "shape"),
    (np.array([["a"] * 2] * 8)[None], "dtype"),
    (np.zeros((2, 8, 2), bool), "dtype"),
    (np.zeros((2, 8, 2), complex), "dtype"),
    ([[[1, 2]] * 8, [[1, 2]] * 7], "cannot be read|dtype"),
    (None, "dtype"),
    ("positions", "dtype"),
])
def test_bad_positions_raise_clear_errors(zara, bad, match):
    with pytest.raises(InputError, match=match):
        zara.predict(bad)


def test_bad_mapping_names_the_track(zara):
    good = _walk(1, 8)[0]
    with pytest.raises(InputError, match=r"positions\['bad'\].*shape"):
        zara.predict({"ok": good, "bad": good[:5]})
    with pytest.raises(InputError, match=r"positions\[3\].*NaN"):
        zara.predict({3: np.full((8, 2), np.nan)})


def test_wrong_units_are_caught(zara):
    centimetres = _walk(5, 8, speed=0.5) * 100  # pedestrians at ~100 m/s
    with pytest.raises(InputError, match="median speed"):
        zara.predict(centimetres)
    assert Predictor("zara1-paper", max_speed=float("inf")).predict(centimetres).shape == (5, 12, 2)


def test_errors_are_value_errors():
    assert issubclass(InputError, PishguError) and issubclass(ModelError, ValueError)


def test_bad_models(tmp_path, capfd):
    with pytest.raises(ModelError, match="unknown model 'nope'.*eth-paper"):
        Predictor("nope")
    with pytest.raises(ModelError, match="does not exist"):
        Predictor(tmp_path / "missing.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 50)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        Predictor(corrupt)
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(bundled_models()["eth-paper"].read_bytes()[:5000])
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        Predictor(truncated)
    with pytest.raises(ModelError, match="threads"):
        Predictor("eth-paper", threads=0)
    with pytest.raises(ModelError):
        Predictor(3.5)
    assert capfd.readouterr().out == ""  # no onnxruntime "EP Error ... Falling back" banner on stdout


def test_foreign_onnx_files_are_rejected(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    from pishgu_edge.card import ModelSpec

    spec = ModelSpec("x", "eth", 8, 12, 2.5, "m", "c", "s", "l", 1)

    def save(name, inputs, outputs, meta=True):
        nodes = [helper.make_node("Identity", [inputs[0][0]], [o[0]]) for o in outputs]
        graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(n, t, s) for n, t, s in inputs],
                                  [helper.make_tensor_value_info(n, t, s) for n, t, s in outputs])
        proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
        proto.ir_version = 8
        if meta:
            for k, v in spec.to_metadata().items():
                entry = proto.metadata_props.add()
                entry.key, entry.value = k, v
        path = tmp_path / f"{name}.onnx"
        onnx.save(proto, str(path))
        return path

    f = TensorProto.FLOAT
    with pytest.raises(ModelError, match="metadata lacks"):
        Predictor(save("nometa", [("positions", f, ["n", 8, 2])], [("future", f, ["n", 8, 2])], meta=False))
    with pytest.raises(ModelError, match=r"expected inputs \['positions'\]"):
        Predictor(save("names", [("x", f, ["n", 8, 2])], [("future", f, ["n", 8, 2])]))
    with pytest.raises(ModelError, match=r"'future' is tensor\(float\) \['n', 8, 2\]; expected .*\[n, 12, 2\]"):
        Predictor(save("shape", [("positions", f, ["n", 8, 2])], [("future", f, ["n", 8, 2])]))
    with pytest.raises(ModelError, match=r"tensor\(double\)"):
        Predictor(save("dtype", [("positions", TensorProto.DOUBLE, ["n", 8, 2])],
                       [("future", TensorProto.DOUBLE, ["n", 12, 2])]))


def test_concurrent_predict_calls_are_safe(zara):
    frames = [_walk(k + 1, 8, seed=k) for k in range(8)]
    expected = [zara.predict(f) for f in frames]
    errors = []

    def worker(offset):
        try:
            for i in range(40):
                k = (i + offset) % len(frames)
                assert np.array_equal(zara.predict(frames[k]), expected[k])
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(j,)) for j in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 20), seed=st.integers(0, 2**16), model=st.sampled_from(["zara1-paper", "zara1", "ngsim-paper"]))
def test_permuting_subjects_permutes_predictions_through_the_runtime(n, seed, model):
    predictor = _predictor(model)
    x = _walk(n, predictor.spec.t_in, seed=seed)
    perm = np.random.default_rng(seed).permutation(n)
    assert np.allclose(predictor.predict(x)[perm], predictor.predict(x[perm]), atol=1e-4, rtol=1e-5)


_PREDICTORS = {}


def _predictor(name):
    if name not in _PREDICTORS:
        _PREDICTORS[name] = Predictor(name if name in bundled_models() else "zara1-paper")
    return _PREDICTORS[name]


# ------------------------------------------------------------------ issue 10: speed check, model files, failures
def test_speed_check_is_a_true_median_and_names_the_fast_subjects(zara):
    """n = 2: the old "median" was the maximum, so one fast subject rejected the frame."""
    slow, fast = _walk(1, 8, speed=0.0)[0], np.zeros((8, 2), np.float32)
    fast[:, 0] = np.arange(8) * 20.0 / 2.5  # 20 m/s, the other stands still
    assert zara.predict(np.stack([fast, slow])).shape == (2, 12, 2)  # median 10 m/s <= 15
    frame = np.stack([fast, fast * 2, slow, fast * 3])
    with pytest.raises(InputError, match=r"median speed 30 m/s exceeds 15.*3 of 4 subjects.*at index 0 \(20\), "
                                         r"1 \(40\), 3 \(60\).*--max-speed inf"):
        zara.predict(frame)
    with pytest.raises(InputError, match=r"'a' \(20\), 'b' \(40\), 'd' \(60\)"):
        zara.predict(dict(zip("abcd", frame)))


class HostileRepr:
    def __repr__(self):
        raise RuntimeError("no repr for you")


def test_a_key_whose_repr_raises_is_never_formatted_unless_needed(zara):
    x = _walk(2, 8)
    key = HostileRepr()
    out = zara.predict({key: x[0], "b": x[1]})
    assert list(out) == [key, "b"]
    with pytest.raises(InputError, match=r"positions\[<HostileRepr object>\].*shape"):
        zara.predict({key: x[0][:5], "b": x[1]})


def _graph_model(tmp_path, name, nodes, t_out=8, initializers=()):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    from pishgu_edge.card import ModelSpec

    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("positions", TensorProto.FLOAT, ["n", 8, 2])],
                              [helper.make_tensor_value_info("future", TensorProto.FLOAT, ["n", t_out, 2])],
                              initializer=list(initializers))
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    proto.ir_version = 8
    for k, v in ModelSpec("crafted", "eth", 8, t_out, 2.5, "m", "c", "s", "l", 1).to_metadata().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    path = tmp_path / f"{name}.onnx"
    onnx.save(proto, str(path))
    return path


def test_a_crafted_model_asking_for_exabytes_fails_as_model_error(tmp_path, capfd):
    """A tiny graph whose run asks for n * 2**60 floats: a ModelError naming the file, not onnxruntime's Fail."""
    pytest.importorskip("onnx")
    from onnx import helper, numpy_helper

    path = _graph_model(tmp_path, "greedy", [
        helper.make_node("Shape", ["positions"], ["shape"], start=0, end=1),
        helper.make_node("Mul", ["shape", "huge"], ["size"]),
        helper.make_node("ConstantOfShape", ["size"], ["big"]),
        helper.make_node("ReduceSum", ["big"], ["total"], keepdims=0),
        helper.make_node("Add", ["positions", "total"], ["future"]),
    ], initializers=[numpy_helper.from_array(np.array([2 ** 60], np.int64), "huge")])
    assert path.stat().st_size < 4096
    model = Predictor(path)
    with pytest.raises(ModelError, match=r"greedy\.onnx.* failed on a frame of 1 subjects"):
        model.predict(_walk(1, 8))
    assert capfd.readouterr().out == ""  # nothing of onnxruntime's on stdout


def test_non_finite_model_output_is_a_model_error(tmp_path):
    pytest.importorskip("onnx")
    from onnx import helper, numpy_helper

    path = _graph_model(tmp_path, "nan", [helper.make_node("Div", ["positions", "zero"], ["future"])],
                        initializers=[numpy_helper.from_array(np.zeros(1, np.float32), "zero")])
    with pytest.raises(ModelError, match=r"nan\.onnx.*non-finite output"):
        Predictor(path).predict(_walk(2, 8))


def test_model_files_are_checked_before_reading(tmp_path, capfd):
    import time

    sparse = tmp_path / "huge.onnx"
    with open(sparse, "wb") as fh:
        fh.truncate(3 * 2 ** 30)  # 3 GiB, no disk used
    start = time.perf_counter()
    with pytest.raises(ModelError, match=r"huge\.onnx' is 3,221,225,472 bytes; a single-file ONNX model is at most"):
        Predictor(sparse)
    assert time.perf_counter() - start < 2.0
    with pytest.raises(ModelError, match="is a directory"):
        Predictor(tmp_path)
    with pytest.raises(ModelError, match="not a regular file"):
        Predictor("/dev/zero")
    (tmp_path / "empty.onnx").write_bytes(b"")
    with pytest.raises(ModelError, match="is empty"):
        Predictor(tmp_path / "empty.onnx")
    assert capfd.readouterr().out == ""


def test_unknown_providers_are_an_error():
    with pytest.raises(ModelError, match=r"unknown onnxruntime execution provider 'Nope'.*CPUExecutionProvider"):
        Predictor("zara1-paper", providers=["Nope"])
    with pytest.raises(ModelError, match="provider 3"):
        Predictor("zara1-paper", providers=["CPUExecutionProvider", 3])
    p = Predictor("zara1-paper", providers="CPUExecutionProvider")
    assert p.provider == "CPUExecutionProvider"
    assert Predictor("zara1-paper", providers=[("CPUExecutionProvider", {})]).provider == "CPUExecutionProvider"


def test_session_is_the_raw_onnxruntime_session(zara):
    import onnxruntime as ort

    assert isinstance(zara.session, ort.InferenceSession)
    x = _walk(3, 8)
    # zara1-paper sees absolute coordinates: the session gets the positions as given.
    np.testing.assert_array_equal(zara.session.run(["future"], zara.session_inputs(x))[0], zara.predict(x))
    # A model with a radius sees each track relative to its own last position, plus its neighbour lists.
    own = Predictor("zara1")
    feed = own.session_inputs(x)
    assert set(feed) >= {"positions", "neighbours"} and np.allclose(feed["positions"][:, -1], 0)
    np.testing.assert_allclose(own.session.run(["future"], feed)[0] + x[:, -1:], own.predict(x), atol=1e-5)


def test_stream_gets_the_models_speed_bound():
    assert Predictor("zara1-paper").stream().max_speed == 15.0
    assert Predictor("ngsim-paper").stream().max_speed == 100.0
    assert Predictor("virat-paper").stream().max_speed is None  # pixels: no bound
    assert Predictor("zara1-paper", max_speed=4.0).stream().max_speed == 4.0
    assert Predictor("zara1-paper").stream(max_speed=None).max_speed is None
