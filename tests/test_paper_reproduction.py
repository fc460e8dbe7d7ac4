"""The bundled ``-paper`` models are the authors' network: they reproduce the paper's ETH/UCY row
through ``pishgu-edge eval`` and the authors' own code's outputs through ``Predictor``.

Needs ../shared (data and reference outputs); skips cleanly without it.
"""
import json

import numpy as np
import pytest
from shared_figures import CV_TEST as CV_ROW
from shared_figures import ETH_UCY_TEST, PAPER_ROW

from pishgu_edge.cli import main
from pishgu_edge.predictor import Predictor

CHECKPOINTS = ("eth", "hotel", "univ", "zara1", "zara2", "virat", "ngsim")
SIZES = (1, 2, 5, 17, 64, 158)
# float32 rounding, relative to the scene's coordinate magnitude (measured worst: 3.1e-6, ngsim n64)
REL_TOL = 2e-5


def _run_eval(shared, tmp_path, split, how):
    out = tmp_path / f"{split}.json"
    argv = ["eval", *how, "--data", str(shared / "data" / "eth_ucy" / split / "test"), "--json", str(out)]
    assert main(argv) == 0
    return json.loads(out.read_text())


@pytest.mark.parametrize("split", sorted(PAPER_ROW))
def test_paper_row(shared, tmp_path, split, capsys):
    res = _run_eval(shared, tmp_path, split, ["--model", f"{split}-paper"])
    capsys.readouterr()
    ade, fde = PAPER_ROW[split]
    samples, scenes = ETH_UCY_TEST[split][:2]
    assert (res["samples"], res["scenes"], res["domain"]) == (samples, scenes, split)
    assert abs(res["ade"] - ade) < 0.005 and abs(res["fde"] - fde) < 0.005, (res["ade"], res["fde"])


@pytest.mark.parametrize("split", sorted(CV_ROW))
def test_constant_velocity_row(shared, tmp_path, split, capsys):
    res = _run_eval(shared, tmp_path, split, ["--baseline", "cv"])
    capsys.readouterr()
    assert res["model"] == "cv" and res["domain"] == split
    assert (round(res["ade"], 4), round(res["fde"], 4)) == CV_ROW[split]


@pytest.fixture(scope="module")
def official(shared):
    path = shared / "reference" / "official_outputs.npz"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("ckpt", CHECKPOINTS)
def test_official_outputs(official, ckpt):
    """Predictor(<ckpt>-paper) returns the authors' code's ``future`` for every scene size."""
    predictor = Predictor(f"{ckpt}-paper")
    worst = 0.0
    for n in SIZES:
        positions = official[f"{ckpt}/n{n}/positions"]
        ref = official[f"{ckpt}/n{n}/future"]
        assert positions.shape == (n, predictor.spec.t_in, 2) and ref.shape == (n, predictor.spec.t_out, 2)
        got = predictor.predict(positions)
        assert got.shape == ref.shape and got.dtype == np.float32
        rel = float(np.abs(got.astype(np.float64) - ref).max()) / max(1.0, float(np.abs(ref).max()))
        worst = max(worst, rel)
        assert rel < REL_TOL, f"{ckpt} n={n}: relative error {rel:.2e}"
        # one frame or many: the dict form gives the same numbers
        if n == 5:
            as_dict = predictor.predict({i: positions[i] for i in range(n)})
            np.testing.assert_array_equal(np.stack([as_dict[i] for i in range(n)]), got)
    print(f"{ckpt}: worst relative error {worst:.2e}")
