"""Train one recipe on all five ETH/UCY splits (and optionally US-101); one summary JSON per recipe.

    python experiments/ablation_sweep.py NAME [--splits eth,hotel,...] -- <python -m export train options>

Writes runs/sweep/NAME/<split>/ (checkpoints, ONNX) and runs/sweep/NAME/summary.json:
per split the best-validation epoch, val and test ADE/FDE measured through the exported ONNX
file, and the averages. Selection between recipes uses the val columns only.
"""
import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export import train  # noqa: E402

SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")


def main() -> int:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser()
    ap.add_argument("name")
    ap.add_argument("--splits", default=",".join(SPLITS))
    a = ap.parse_args(own)
    base = ROOT / "runs" / "sweep" / a.name
    base.mkdir(parents=True, exist_ok=True)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    train.add_cli(sub)
    rows = {}
    if (base / "summary.json").exists():  # keep splits run earlier under this name
        rows = json.loads((base / "summary.json").read_text()).get("splits", {})
    for split in a.splits.split(","):
        t0 = time.time()
        dom = ["--domain", "us101"] if split == "us101" else ["--domain", "eth_ucy", "--split", split]
        args = parser.parse_args(["train", *dom, *extra, "--no-progress", "--run-dir", str(base / split),
                                  "--out", str(base / split / f"{split}.onnx")])
        try:
            rc = args.func(args)
        except Exception as e:  # e.g. an export failure: keep the checkpoints, go on
            print(f"{a.name}/{split}: failed: {e!r}", file=sys.stderr)
            continue
        if rc:
            return rc
        r = json.loads((base / split / "result.json").read_text())
        rows[split] = {k: r[k] for k in ("best_epoch", "train_seconds", "val", "test", "cv_val", "cv_test")}
        rows[split]["wall_seconds"] = round(time.time() - t0, 1)
        json.dump({"name": a.name, "args": extra, "splits": rows}, open(base / "summary.json", "w"), indent=2)
    rows = {k: rows[k] for k in sorted(rows, key=lambda k: (SPLITS + ("us101",)).index(k))}
    eth = [s for s in rows if s in SPLITS]
    if eth:
        avg = {f"{p}_{m}": sum(rows[s][p][m] for s in eth) / len(eth) for p in ("val", "test") for m in ("ade", "fde")}
        summary = {"name": a.name, "args": extra, "splits": rows, "avg": avg}
        json.dump(summary, open(base / "summary.json", "w"), indent=2)
        print(a.name, json.dumps(avg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
