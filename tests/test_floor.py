"""benchmarks/floor.py counts the network's FLOP from its own graph."""
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnx")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from floor import graph_flops  # noqa: E402

from pishgu_edge import Predictor  # noqa: E402


def test_flop_count_from_the_graph_is_linear_in_subjects_and_matches_the_papers_network():
    path = Predictor("ngsim-paper").path
    per_subject = [graph_flops(path, n) / n for n in (1, 158, 2048)]
    assert per_subject[0] > per_subject[1]  # the frame's GIN sum is one product per frame, not per subject
    assert per_subject[1] / per_subject[2] < 1.01  # nothing n x n in the paper's graph
    # ../shared/README.md: about 179k multiply-adds per subject (15 -> 25); the graph adds its small fixed products.
    assert 2 * 179e3 <= per_subject[1] <= 1.1 * 2 * 179e3
    local = Predictor("us101").path  # a model with neighbour lists: still linear
    assert graph_flops(local, 4096) / graph_flops(local, 256) == pytest.approx(16, rel=0.01)
