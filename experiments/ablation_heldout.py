"""Held-out-scene validation (exploratory): train on a split's train/ files minus one scene,
validate on that scene's val/ file. Uses train/ and val/ only, never test/.

    python experiments/ablation_heldout.py SPLIT SCENE_PREFIX NAME [TrainOptions overrides as k=v ...]
e.g. python experiments/ablation_heldout.py hotel biwi_eth noise aug_noise=0.02
Writes runs/heldout/<SPLIT>_<SCENE>_<NAME>/heldout.json.
"""
import json
import sys
from dataclasses import fields, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export import train  # noqa: E402
from pishgu_edge.datasets import concat_windows, sgan_windows  # noqa: E402
from pishgu_edge.domains import get_domain  # noqa: E402


def main() -> int:
    split, scene, name, *kv = sys.argv[1:]
    o = train.TrainOptions(loss="l2", lr=3e-3)
    types = {f.name: f.type for f in fields(train.TrainOptions)}
    for item in kv:
        k, v = item.split("=", 1)
        t = types[k]
        o = replace(o, **{k: (v == "True") if t in ("bool", bool) else float(v) if t in ("float", float)
                          else int(v) if t in ("int", int) else v})
    base = ROOT.parent / "shared" / "data" / "eth_ucy" / split
    tr = concat_windows([sgan_windows(f) for f in sorted((base / "train").glob("*.txt"))
                         if not f.name.startswith(scene)])
    va = concat_windows([sgan_windows(f) for f in sorted((base / "val").glob("*.txt")) if f.name.startswith(scene)])
    dom = get_domain(split)
    run = ROOT / "runs" / "heldout" / f"{split}_{scene}_{name}"
    res = train.fit(o, tr, va, dom, run, progress=False)
    cv = train.cv_scores(va, dom)
    out = {"split": split, "held_out": scene, "name": name, "options": kv, "best_epoch": res.best_epoch,
           "val": res.best_val, "cv_val": cv, "train_samples": tr.n_samples, "val_samples": va.n_samples}
    (run / "heldout.json").write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("split", "held_out", "name", "best_epoch")}),
          f"val {res.best_val['ade']:.4f}/{res.best_val['fde']:.4f} cv {cv['ade']:.4f}/{cv['fde']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
