"""Smoke test of an installed ``pishgu_edge``: the same file runs on the x86 host and on arm64.

Python 3.8-compatible on purpose (JetPack 5 ships Python 3.8); standard library + numpy only,
apart from the package under test.

    smoke.py make-input IN.npy              deterministic (n, 8, 2) float32 positions, no RNG
    smoke.py predict IN.npy OUT.npz [--model NAME]
                                            Predictor(NAME).predict on every batch size in
                                            BATCHES; checks shape (n, 12, 2) and finiteness; and
                                            a BLOCKS_N frame with threads=2 (row blocks, each
                                            with the rest as context) against one call; and
                                            RADIUS_MODEL on a TREE_N frame (neighbour lists by
                                            scipy's k-d tree, checked against all pairs)
    smoke.py compare REF.npz OTHER.npz [--atol A] [--rtol R]
                                            element-wise agreement of two predict outputs

Every check prints one ``PASS ...`` or ``FAIL ...`` line; a failed check exits 1.
"""
import argparse
import platform
import sys

import numpy as np

T_IN, T_OUT = 8, 12
BATCHES = (1, 6)  # a lone pedestrian, and a small crowd (the graph has edges)
BLOCKS_N = 160  # large enough for Predictor(threads=2) to split the frame into row blocks
RADIUS_MODEL = "eth"  # a model with a neighbour radius: its lists come from scipy's k-d tree ...
TREE_N = 300  # ... on frames of more than pishgu_edge.neighbours.DENSE_MAX subjects
N_MAX = max(BLOCKS_N, TREE_N)
DEFAULT_MODEL = "eth-paper"


def _fail(msg):
    print("FAIL " + msg)
    sys.exit(1)


def make_input(n=N_MAX):
    """Walkers in metres, 0.4 s apart: straight, curving and slowing paths, all closed-form."""
    t = np.arange(T_IN, dtype=np.float64) * 0.4
    out = np.empty((n, T_IN, 2), dtype=np.float64)
    for i in range(n):
        speed = 0.8 + 0.15 * (i % 10)
        heading = 0.7 * i
        turn = 0.08 * ((-1) ** i)  # rad/s
        ang = heading + turn * t
        out[i, :, 0] = 2.0 * i + speed * t * np.cos(ang)
        out[i, :, 1] = -1.5 * i + speed * t * np.sin(ang)
    return out.astype(np.float32)


def _versions():
    parts = ["python " + platform.python_version(), "machine " + platform.machine(),
             "numpy " + np.__version__]
    try:
        import scipy
        parts.append("scipy " + scipy.__version__)
    except Exception as e:  # noqa: BLE001 - reported, and the neighbour step then fails
        parts.append("scipy import failed: %r" % (e,))
    try:
        import onnxruntime as ort
        parts.append("onnxruntime " + ort.__version__)
    except Exception as e:  # noqa: BLE001 - reported, and the predict step then fails
        parts.append("onnxruntime import failed: %r" % (e,))
    import pishgu_edge
    parts.append("pishgu_edge " + str(getattr(pishgu_edge, "__version__", "?")))
    return ", ".join(parts)


def predict(inp, out, model):
    from pishgu_edge import Predictor

    print("INFO " + _versions())
    x = np.load(inp)
    p = Predictor(model)
    res = {}
    for n in BATCHES:
        y = p.predict(x[:n])
        y = np.asarray(y)
        tag = "%s predict n=%d on %s" % (model, n, platform.machine())
        if y.shape != (n, T_OUT, 2):
            _fail("%s: shape %s, expected %s" % (tag, y.shape, (n, T_OUT, 2)))
        if not np.all(np.isfinite(y)):
            _fail("%s: %d non-finite values" % (tag, int(np.size(y) - np.isfinite(y).sum())))
        # Informational: how far the first predicted point lies from the last observed one.
        gap = float(np.max(np.linalg.norm(y[:, 0] - x[:n, -1], axis=-1)))
        print("PASS %s: shape %s, finite, dtype %s (first step %.2f from last observed)"
              % (tag, y.shape, y.dtype, gap))
        res["n%d" % n] = y
    whole, blocks = p.predict(x[:BLOCKS_N]), Predictor(model, threads=2).predict(x[:BLOCKS_N])
    tag = "%s predict n=%d threads=2 on %s" % (model, BLOCKS_N, platform.machine())
    diff = float(np.max(np.abs(blocks - whole)))
    if blocks.shape != whole.shape or diff > 1e-5 * max(1.0, float(np.max(np.abs(whole)))):
        _fail("%s: differs from one call by %.3g" % (tag, diff))
    print("PASS %s: equals one call (max difference %.3g)" % (tag, diff))
    res["n%d" % BLOCKS_N], res["n%d_threads2" % BLOCKS_N] = whole, blocks
    res["%s_n%d" % (RADIUS_MODEL, TREE_N)] = neighbours(x[:TREE_N])
    np.savez(out, **res)


def neighbours(x):
    """The k-d tree neighbour lists of a TREE_N frame against all pairs, and RADIUS_MODEL's prediction of it."""
    from pishgu_edge import Predictor
    from pishgu_edge.neighbours import neighbour_lists

    p = Predictor(RADIUS_MODEL)
    radius, k = p.spec.neighbour_radius, p.spec.max_neighbours
    last = x[:, -1].astype(np.float64)
    lists = neighbour_lists(last, radius, k)
    tag = "%s neighbour lists n=%d on %s" % (RADIUS_MODEL, len(x), platform.machine())
    for i in range(len(x)):  # the rule: the k smallest (squared distance, index) within the radius
        d2 = np.square(last - last[i]).sum(-1)
        near = np.flatnonzero(d2 < radius * radius)
        near = near[near != i]
        want = near[np.lexsort((near, d2[near]))][:k]
        if sorted(lists[i][lists[i] >= 0].tolist()) != sorted(want.tolist()):
            _fail("%s: subject %d has %s, expected %s" % (tag, i, lists[i].tolist(), want.tolist()))
    print("PASS %s: the k nearest within %g for every subject" % (tag, radius))
    y = np.asarray(p.predict(x))
    if y.shape != (len(x), T_OUT, 2) or not np.all(np.isfinite(y)):
        _fail("%s predict n=%d: shape %s or non-finite values" % (RADIUS_MODEL, len(x), y.shape))
    print("PASS %s predict n=%d on %s: shape %s, finite" % (RADIUS_MODEL, len(x), platform.machine(), y.shape))
    return y


def compare(ref, other, atol, rtol):
    a, b = np.load(ref), np.load(other)
    ok = True
    for k in sorted(a.files):
        if k not in b.files:
            print("FAIL compare %s: missing in %s" % (k, other))
            ok = False
            continue
        x, y = a[k].astype(np.float64), b[k].astype(np.float64)
        diff = float(np.max(np.abs(x - y))) if x.size else 0.0
        good = x.shape == y.shape and bool(np.allclose(x, y, atol=atol, rtol=rtol))
        print("%s compare %s: max|x86 - arm64| = %.3g (atol %g, rtol %g)"
              % ("PASS" if good else "FAIL", k, diff, atol, rtol))
        ok = ok and good
    if not ok:
        sys.exit(1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd")
    s = sub.add_parser("make-input")
    s.add_argument("out")
    s = sub.add_parser("predict")
    s.add_argument("inp")
    s.add_argument("out")
    s.add_argument("--model", default=DEFAULT_MODEL)
    s = sub.add_parser("compare")
    s.add_argument("ref")
    s.add_argument("other")
    s.add_argument("--atol", type=float, default=1e-4)
    s.add_argument("--rtol", type=float, default=1e-5)
    a = ap.parse_args(argv)
    if a.cmd == "make-input":
        np.save(a.out, make_input())
    elif a.cmd == "predict":
        predict(a.inp, a.out, a.model)
    elif a.cmd == "compare":
        compare(a.ref, a.other, a.atol, a.rtol)
    else:
        ap.error("a command is required")


if __name__ == "__main__":
    main()
