"""Print a markdown table of runs/sweep/*/summary.json (val = selection, test = report only)
and collect them into benchmarks/ablation_results.json."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")


def main() -> int:
    rows, out = [], {}
    for f in sorted((ROOT / "runs" / "sweep").glob("*/summary.json")):
        s = json.loads(f.read_text())
        out[s["name"]] = s
        sp = s["splits"]
        cells = []
        for k in SPLITS:
            if k in sp:
                r = sp[k]
                cells.append(f"{r['val']['ade']:.4f} / {r['test']['ade']:.3f}/{r['test']['fde']:.3f} "
                             f"(ep {r['best_epoch']})")
            else:
                cells.append("-")
        done = [k for k in SPLITS if k in sp]
        if done:
            va = sum(sp[k]["val"]["ade"] for k in done) / len(done)
            vf = sum(sp[k]["val"]["fde"] for k in done) / len(done)
            ta = sum(sp[k]["test"]["ade"] for k in done) / len(done)
            tf = sum(sp[k]["test"]["fde"] for k in done) / len(done)
            avg = f"{va:.4f}/{vf:.4f} | {ta:.3f}/{tf:.3f} ({len(done)})"
        else:
            avg = "-"
        extra = ""
        if "us101" in sp:
            r = sp["us101"]
            extra = (f" us101 val {r['val']['ade']:.4f}/{r['val']['fde']:.4f}"
                     f" test {r['test']['ade']:.4f}/{r['test']['fde']:.4f}")
        rows.append(f"| {s['name']} | `{' '.join(s['args'])}` | " + " | ".join(cells) + f" | {avg} |{extra}")
    print("| recipe | options | " + " | ".join(SPLITS) + " | avg val ADE/FDE, test ADE/FDE |")
    print("|---" * (len(SPLITS) + 3) + "|")
    print("\n".join(rows))
    (ROOT / "benchmarks" / "ablation_results.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
