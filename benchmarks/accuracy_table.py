"""Regenerate the README's accuracy tables, every number measured through ``pishgu_edge.evaluate``
on the bundled ONNX files (onnxruntime, one call per scene).

    python benchmarks/accuracy_table.py                   # markdown to stdout
    python benchmarks/accuracy_table.py --readme docs/results.md  # replace the text between the markers
    python benchmarks/accuracy_table.py --json results.json # also the numbers as JSON ('-': stdout)

ETH/UCY (leave-one-out test sets, Social-GAN windows, 8 -> 12 steps at 2.5 FPS, metres): per split
the project's own model (bundled ``<split>``, "—" when absent), the authors' weights (bundled
``<split>-paper``, measured), the paper's published Table 2 figures
(``../shared/reference/paper_tables.json``) and constant velocity; ADE / FDE, and parameters.
US-101 (CommonRoad NGSIM US-101, test scenarios, 15 -> 25 steps at 10 Hz): the own ``us101``
model, constant velocity and the authors' NGSIM weights (trained in another coordinate frame),
ADE, FDE and RMSE at 0.5 .. 2.5 s.

Needs ../shared (the data); ``--shared`` points elsewhere.
"""
import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pishgu_edge.datasets import load_windows  # noqa: E402
from pishgu_edge.domains import (  # noqa: E402
    ETH_UCY_SPLITS,
    get_domain,
    model_domain,  # noqa: E402
)
from pishgu_edge.errors import PishguError  # noqa: E402
from pishgu_edge.evaluate import cv_predict_fn, evaluate  # noqa: E402
from pishgu_edge.predictor import Predictor  # noqa: E402
from pishgu_edge.registry import bundled_models  # noqa: E402

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
DASH = "—"
US101_CSV = Path("data") / "ngsim_us101_commonroad" / "us101_scenarios.csv"


def _measure(model: Optional[str], data: Path, domain_name: str, split: str = "test") -> Optional[Dict[str, Any]]:
    """Scores of a bundled model (None when it is not bundled) or, with model None, of constant
    velocity, on ``data`` in domain ``domain_name``."""
    if model is None:
        dom = get_domain(domain_name)
        res = evaluate(cv_predict_fn(dom.t_out), load_windows(data, dom, split=split), dom)
        res["parameters"] = 0
        return res
    if model not in bundled_models():
        return None
    predictor = Predictor(model)
    dom = model_domain(predictor.spec)
    want = get_domain(domain_name)
    if (dom.t_in, dom.t_out, dom.fps) != (want.t_in, want.t_out, want.fps):
        raise PishguError(f"model {model}: {dom.t_in} -> {dom.t_out} at {dom.fps:g} FPS, but {domain_name} "
                          f"data is scored {want.t_in} -> {want.t_out} at {want.fps:g} FPS")
    res = evaluate(predictor.predict, load_windows(data, dom, split=split), dom)
    res["parameters"] = int(predictor.spec.parameters)
    res["model"] = model
    return res


def measure(shared: Path) -> Dict[str, Any]:
    tables = json.loads((shared / "reference" / "paper_tables.json").read_text())
    published = tables["eth_ucy_table2_metres_ade_fde"]
    cols = published["columns"]
    eth_ucy: Dict[str, Dict[str, Any]] = {}
    for split in ETH_UCY_SPLITS:
        data = shared / "data" / "eth_ucy" / split / "test"
        pub = published["Pishgu"][cols.index(split)]
        eth_ucy[split] = {
            "ours": _measure(split, data, split),
            "paper_measured": _measure(f"{split}-paper", data, split),
            "paper_published": {"ade": pub[0], "fde": pub[1]},
            "cv": _measure(None, data, split),
        }
    avg: Dict[str, Any] = {}
    for key in ("ours", "paper_measured", "cv"):
        rows = [eth_ucy[s][key] for s in ETH_UCY_SPLITS]
        avg[key] = None if any(r is None for r in rows) else {
            m: sum(r[m] for r in rows) / len(rows) for m in ("ade", "fde")}
    pub = published["Pishgu"][cols.index("avg")]
    avg["paper_published"] = {"ade": pub[0], "fde": pub[1]}
    eth_ucy["avg"] = avg

    csv_path = shared / US101_CSV
    ngsim_pub = tables["ngsim_table3_metres"]
    p = dict(zip(ngsim_pub["columns"], ngsim_pub["Pishgu"]))
    us101 = {
        "split": "test",
        "ours": _measure("us101", csv_path, "us101"),
        "cv": _measure(None, csv_path, "us101"),
        "ngsim_paper_measured": _measure("ngsim-paper", csv_path, "us101"),
        "paper_published": {"data": "NGSIM US-101 + I-80, CS-LSTM split (not this data)",
                            "ade": p["ade"], "fde": p["fde"],
                            "rmse": [p[f"rmse_{k}s"] for k in range(1, 6)],
                            "rmse_seconds": [0.5, 1.0, 1.5, 2.0, 2.5], "params_k": p.get("params_k"),
                            "caveat": ngsim_pub.get("caveat", "")},
    }
    return {"eth_ucy": eth_ucy, "eth_ucy_paper_params_m": published.get("params_m", {}).get("Pishgu"),
            "us101": us101}


def _pair(r: Optional[Dict[str, Any]], digits: int = 3) -> str:
    return DASH if r is None else f"{r['ade']:.{digits}f} / {r['fde']:.{digits}f}"


def _params(r: Optional[Dict[str, Any]]) -> str:
    return DASH if r is None else f"{r['parameters']:,}"


def markdown(res: Dict[str, Any]) -> str:
    e = res["eth_ucy"]
    out: List[str] = [
        "ETH/UCY test sets (leave-one-out, 8 -> 12 steps at 2.5 FPS), ADE / FDE in metres:",
        "",
        "| split | ours | authors' weights (measured) | paper (published) | constant velocity |",
        "|---|---|---|---|---|",
    ]
    for split in ETH_UCY_SPLITS + ("avg",):
        row = e[split]
        out.append(f"| {split} | {_pair(row['ours'])} | {_pair(row['paper_measured'])} | "
                   f"{_pair(row['paper_published'], 2)} | {_pair(row['cv'])} |")

    def params(key: str) -> str:
        vals = sorted({e[s][key]["parameters"] for s in ETH_UCY_SPLITS if e[s][key] is not None})
        return DASH if not vals else " / ".join(f"{v:,}" for v in vals)

    pm = res.get("eth_ucy_paper_params_m")
    out.append(f"| parameters | {params('ours')} | {params('paper_measured')} | "
               f"{DASH if pm is None else f'{pm:g} M'} | 0 |")
    u = res["us101"]
    secs = (u["cv"] or {}).get("rmse_seconds", [0.5, 1.0, 1.5, 2.0, 2.5])
    out += [
        "",
        "NGSIM US-101 (CommonRoad conversion, test scenarios, 15 -> 25 steps at 10 Hz), metres:",
        "",
        "| model | ADE | FDE | " + " | ".join(f"RMSE {s:g} s" for s in secs) + " | parameters |",
        "|---|---|---|" + "---|" * len(secs) + "---|",
    ]

    def us_row(name: str, r: Optional[Dict[str, Any]], digits: int = 3, params: Optional[str] = None) -> str:
        if r is None:
            return f"| {name} | " + " | ".join([DASH] * (2 + len(secs) + 1)) + " |"
        cells = [f"{r['ade']:.{digits}f}", f"{r['fde']:.{digits}f}"] + [f"{v:.{digits}f}" for v in r["rmse"]]
        return f"| {name} | " + " | ".join(cells) + f" | {params if params is not None else _params(r)} |"

    out.append(us_row("ours (`us101`)", u["ours"]))
    out.append(us_row("constant velocity", u["cv"]))
    out.append(us_row("authors' NGSIM weights (measured)¹", u["ngsim_paper_measured"]))
    pk = u["paper_published"].get("params_k")
    out.append(us_row("paper (published, other data)²", u["paper_published"], 2,
                      params=DASH if pk is None else f"{pk:g} k"))
    n = (u["cv"] or {}).get("samples")
    out += [
        "",
        (f"{n:,} test samples ({u['cv']['scenes']:,} scenes). " if n else "") +
        "¹ Trained in the CS-LSTM coordinate frame of the authors' NGSIM preprocessing; absolute coordinates "
        "make it meaningless in any other frame.  ",
        "² The paper's Table 3 on the CS-LSTM NGSIM split (US-101 + I-80); RMSE columns shifted to 0.5 .. 2.5 s "
        "per the authors' statement that their NGSIM data is 10 Hz.",
        "",
        "_Measured by `python benchmarks/accuracy_table.py` on the bundled ONNX files._",
    ]
    return "\n".join(out)


def replace_between_markers(text: str, body: str, where: str = "README") -> str:
    b, e = text.find(BEGIN), text.find(END)
    if b < 0 or e < 0 or e < b:
        raise PishguError(f"{where}: expected the markers {BEGIN} and {END} (in that order) around the results")
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise PishguError(f"{where}: the markers {BEGIN} / {END} must each appear exactly once")
    return text[: b + len(BEGIN)] + "\n" + body.rstrip("\n") + "\n" + text[e:]


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared", help="the shared folder (data)")
    ap.add_argument("--readme", type=Path, help=f"replace the text between {BEGIN} and {END} in this file")
    ap.add_argument("--json", metavar="OUT", help="write the measurements as JSON to OUT ('-': stdout)")
    args = ap.parse_args(argv)
    try:
        if not (args.shared / "data").is_dir():
            raise PishguError(f"{args.shared}: no data folder; point --shared at the shared material")
        readme_text = None
        if args.readme is not None:
            try:
                readme_text = args.readme.read_text(encoding="utf-8")
            except OSError as e:
                raise PishguError(f"{args.readme}: cannot read: {e.strerror or e}") from None
            replace_between_markers(readme_text, "", str(args.readme))  # fail before measuring
        res = measure(args.shared)
        md = markdown(res)
        if args.json == "-":
            json.dump(res, sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            print(md)
            if args.json:
                Path(args.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
        if readme_text is not None:
            args.readme.write_text(replace_between_markers(readme_text, md, str(args.readme)), encoding="utf-8")
            print(f"updated {args.readme}", file=sys.stderr)
    except PishguError as e:
        print(f"accuracy_table: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
