"""Leave-one-data-set-out table from training summaries (`python -m export train ... --json runs/logs/X.json`).

    python experiments/lodo_table.py runs/logs [--prefix ped-]

Groups summaries by recipe (the file name without the held-out set and seed: `ped-<recipe>-<set>-s<seed>.json`;
today's recipe files are `ped-<set>-s<seed>.json`, shown as `base`) and prints, per recipe and held-out set, the
test ADE / FDE relative to constant velocity on the same windows (mean and spread over seeds), the mean over sets,
and the selection figure (ETH/UCY `_val` ADE).
"""
import argparse
import json
import re
import statistics
from collections import defaultdict
from pathlib import Path

NAME = re.compile(r"^(?P<kind>ped|veh)-(?:(?P<recipe>.+)-)?(?P<set>[a-z0-9]+)-s(?P<seed>\d+)\.json$")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path)
    parser.add_argument("--kind", default="ped", choices=["ped", "veh"])
    args = parser.parse_args()
    runs = defaultdict(lambda: defaultdict(list))
    for path in sorted(args.folder.glob("*.json")):
        m = NAME.match(path.name)
        if not m or m["kind"] != args.kind or m["set"] == "all":
            continue
        res = json.loads(path.read_text())
        runs[m["recipe"] or "base"][m["set"]].append(
            (int(m["seed"]), res["test"]["ade"] / res["cv_test"]["ade"] - 1,
             res["test"]["fde"] / res["cv_test"]["fde"] - 1, res["val"]["ade"]))
    sets = sorted({s for r in runs.values() for s in r})
    print("| recipe | " + " | ".join(f"{s} ADE / FDE vs CV" for s in sets) + " | mean ADE / FDE | val ADE | seeds |")
    print("|---" * (len(sets) + 4) + "|")
    for recipe, by_set in sorted(runs.items()):
        cells, ades, fdes, vals, seeds = [], [], [], [], set()
        for s in sets:
            rows = by_set.get(s, [])
            if not rows:
                cells.append("-")
                continue
            a, f = [r[1] for r in rows], [r[2] for r in rows]
            spread = f" (+-{statistics.pstdev(a) * 100:.1f})" if len(a) > 1 else ""
            cells.append(f"{statistics.mean(a) * 100:+.1f}%{spread} / {statistics.mean(f) * 100:+.1f}%")
            ades.append(statistics.mean(a))
            fdes.append(statistics.mean(f))
            vals += [r[3] for r in rows]
            seeds |= {r[0] for r in rows}
        mean = f"{statistics.mean(ades) * 100:+.1f}% / {statistics.mean(fdes) * 100:+.1f}%" if ades else "-"
        print(f"| {recipe} | " + " | ".join(cells) + f" | {mean} | {statistics.mean(vals):.4f} | "
              f"{','.join(map(str, sorted(seeds)))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
