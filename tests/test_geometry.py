"""pishgu_edge.geometry: image pixels to the ground plane by a homography."""
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pishgu_edge.errors import DataError, InputError
from pishgu_edge.geometry import Homography

# A known perspective homography (image pixels -> metres), of the size a calibrated street camera has.
KNOWN_H = np.array([[2.8128700e-02, 2.0091900e-03, -4.6693600e+00],
                  [8.0625700e-04, 2.5195500e-02, -5.0608800e+00],
                  [3.4555400e-04, 9.2512200e-05, 4.6255300e-01]])


def _ground(h, uv):
    """(x, y) = (H (u, v, 1))[:2] / w, written out point by point."""
    out = []
    for u, v in uv:
        x, y, w = h @ np.array([u, v, 1.0])
        out.append((x / w, y / w))
    return np.array(out)


def test_known_homography_maps_like_the_formula_and_back():
    h = Homography(KNOWN_H)
    uv = np.array([[0.0, 0.0], [320.0, 240.0], [639.0, 479.0], [100.5, 400.25]])
    np.testing.assert_allclose(h.to_ground(uv), _ground(KNOWN_H, uv), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(h.to_image(h.to_ground(uv)), uv, atol=1e-8)
    np.testing.assert_allclose(h.to_ground([320.0, 240.0]), _ground(KNOWN_H, [[320.0, 240.0]]))  # one point
    np.testing.assert_allclose(Homography(KNOWN_H * -7.0).to_ground(uv), h.to_ground(uv), rtol=1e-12)  # up to scale
    assert h.matrix.flags.writeable is False


def test_a_uniform_scale_is_a_homography_too():
    h = Homography(np.diag([0.02, 0.02, 1.0]))
    np.testing.assert_allclose(h.to_ground([[100.0, 50.0]]), [[2.0, 1.0]])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(4, 12))
def test_from_points_recovers_the_homography(seed, n):
    rng = np.random.default_rng(seed)
    true = Homography(KNOWN_H)
    uv = rng.uniform([0, 0], [640, 480], (n, 2))
    if n == 4 and abs(np.linalg.det(np.c_[uv[:3], np.ones(3)])) < 1e3:
        return  # nearly collinear: no well-posed answer
    est = Homography.from_points(uv, true.to_ground(uv))
    probe = rng.uniform([0, 0], [640, 480], (20, 2))
    np.testing.assert_allclose(est.to_ground(probe), true.to_ground(probe), atol=1e-6)


def test_from_points_rejects_degenerate_input():
    line = [[0, 0], [1, 1], [2, 2], [3, 3]]
    with pytest.raises(InputError, match="do not determine"):
        Homography.from_points(line, [[0, 0], [1, 0], [0, 1], [1, 1]])
    with pytest.raises(InputError, match=">= 4"):
        Homography.from_points([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]])
    with pytest.raises(InputError, match="NaN"):
        Homography.from_points([[0, 0], [1, 0], [0, 1], [np.nan, 1]], np.zeros((4, 2)))


@pytest.mark.parametrize("bad, match", [
    (np.zeros((3, 3)), "singular"),
    ([[1, 2, 3], [2, 4, 6], [0, 0, 1]], "singular"),
    (np.eye(2), "shape"),
    ([[1, 0, 0], [0, np.inf, 0], [0, 0, 1]], "NaN/inf"),
    ("eye", "3x3"),
])
def test_bad_matrices(bad, match):
    with pytest.raises(InputError, match=match):
        Homography(bad)


def test_points_on_or_beyond_the_horizon():
    h = Homography(KNOWN_H)
    horizon_v = -(KNOWN_H[2, 0] * 0 + KNOWN_H[2, 2]) / KNOWN_H[2, 1]  # w = 0 at u = 0
    with pytest.raises(InputError, match="horizon line: it maps to infinity"):
        h.to_ground([[0.0, horizon_v]])
    with pytest.raises(InputError, match=r"index 1.*beyond the horizon"):
        h.to_ground([[10.0, 10.0], [0.0, horizon_v - 500.0], [20.0, 30.0]])
    assert h.first_invalid([[10.0, 10.0], [20.0, 30.0]]) is None
    assert h.first_invalid([[10.0, 10.0], [0.0, horizon_v - 500.0], [20.0, 30.0]])[0] == 1


def test_from_file(tmp_path):
    p = tmp_path / "H.txt"
    p.write_text("# camera 1\n" + "\n".join("   ".join(f"{v:.7e}" for v in row) for row in KNOWN_H) + "\n\n")
    np.testing.assert_allclose(Homography.from_file(p).matrix, Homography(KNOWN_H).matrix)
    p.write_bytes(b"\xef\xbb\xbf1, 0, 0\n0;1;0\n0\t0\t1  # identity\n")
    np.testing.assert_array_equal(Homography.from_file(p).matrix, np.eye(3))


@pytest.mark.parametrize("text, match", [
    ("1 0 0\n0 1 0\n", r"H\.txt:2: 2 row\(s\); expected a 3x3"),
    ("1 0 0\n0 1\n0 0 1\n", r"H\.txt:2: expected three numbers per row"),
    ("1 0 0\n0 x 0\n0 0 1\n", r"H\.txt:2: expected three numbers"),
    ("1 0 0\n0 1 0\n0 0 1\n1 1 1\n", r"H\.txt:4: more than three rows"),
    ("1 2 3\n2 4 6\n0 0 1\n", r"H\.txt: homography is singular"),
    ("", r"H\.txt:1: 0 row"),
])
def test_from_file_errors(tmp_path, text, match):
    p = tmp_path / "H.txt"
    p.write_text(text)
    with pytest.raises(DataError, match=match):
        Homography.from_file(p)


def test_from_file_missing_and_binary(tmp_path):
    with pytest.raises(DataError, match="cannot open homography"):
        Homography.from_file(tmp_path / "nope.txt")
    (tmp_path / "b.txt").write_bytes(b"1 0 0\n\xff\xfe\n")
    with pytest.raises(DataError, match=r"b\.txt:2: byte 0xff"):
        Homography.from_file(tmp_path / "b.txt")


def test_geometry_is_numpy_only():
    code = "import pishgu_edge.geometry, sys; print(sorted(m for m in ('onnxruntime', 'torch', 'export', " \
           "'pishgu_edge.cli') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "[]"
