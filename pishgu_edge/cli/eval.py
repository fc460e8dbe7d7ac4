"""``pishgu-edge eval``: score a model, or constant velocity, on labelled data; ``plot_scenes``
draws a few of the scored scenes. The scoring itself is :mod:`pishgu_edge.evaluate`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Union

import numpy as np

from .. import predictor
from ..datasets import US101_SPLITS, load_windows
from ..domains import DOMAINS, Domain, get_domain, model_domain
from ..errors import DataError, PishguError
from ..evaluate import noisy_windows, predict_windows, score, score_baselines
from ..formats import LABELLED_KINDS, data_files, default_domain, detect_kind
from ..metrics import baseline_predict, parse_baseline
from ..windows import Windows
from .args import add_max_speed, add_threads
from .plots import pyplot

__all__ = ["plot_scenes", "add_cli", "run"]


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------
def plot_scenes(windows: Windows, pred: np.ndarray, out: Union[str, Path], n: int = 4,
                title: str = "", units: str = "") -> Path:
    """Draw ``n`` scenes (evenly spread over the data) to ``out`` (PNG): observed (solid), true
    future (dashed) and predicted (dotted) paths of every subject."""
    plt = pyplot()
    n = max(1, min(int(n), windows.n_scenes))
    picks = np.unique(np.linspace(0, windows.n_scenes - 1, n).round().astype(int))
    cols = min(len(picks), 4)
    rows = -(-len(picks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    cmap = plt.get_cmap("tab10")
    for ax in axes.ravel()[len(picks):]:
        ax.axis("off")
    for ax, s in zip(axes.ravel(), picks):
        sc = windows.get_scene(int(s))
        p = pred[windows.scene_slice(int(s))]
        for j in range(sc.obs.shape[0]):
            c = cmap(j % 10)
            o, f, q = sc.obs[j], sc.fut[j], p[j]
            ax.plot(o[:, 0], o[:, 1], "-", color=c, lw=1.6, label="observed" if j == 0 else None)
            ax.plot(np.r_[o[-1:, 0], f[:, 0]], np.r_[o[-1:, 1], f[:, 1]], "--", color=c, lw=1.2,
                    label="true" if j == 0 else None)
            ax.plot(np.r_[o[-1:, 0], q[:, 0]], np.r_[o[-1:, 1], q[:, 1]], ":", color=c, lw=1.8,
                    label="predicted" if j == 0 else None)
            ax.plot(o[-1, 0], o[-1, 1], "o", color=c, ms=3)
        ax.set_title(f"{Path(sc.source).name} @ {sc.first_frame} ({sc.obs.shape[0]} subjects)",
                     fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        if units:
            ax.set_xlabel(f"x [{units}]", fontsize=8)
            ax.set_ylabel(f"y [{units}]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes.ravel()[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``eval`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "eval", help="score a model (or constant velocity) on labelled data",
        description="Score a model, or the constant-velocity baseline, on Social-GAN text "
                    "(a file or folder, e.g. eth_ucy/zara1/test), the US-101 CSV or vehicle CSVs (a file "
                    "or folder): ADE/FDE, and RMSE per horizon second for vehicles. One predict call per "
                    "scene; a folder also gets a per-file breakdown. Data whose rate or units cannot match "
                    "the model's card (Social-GAN text: 2.5 Hz metres; vehicle CSVs: 10 Hz metres) is refused.")
    p.add_argument("--model", help="bundled model name or path to an .onnx file")
    p.add_argument("--data", required=True,
                   help="Social-GAN .txt file or folder, the US-101 CSV, or a vehicle .csv file or folder")
    p.add_argument("--baseline", type=_baseline_name, metavar="NAME",
                   help="a kinematic baseline: cv (= cv1, the last step repeated), cv<k> (constant velocity over the "
                        "last k steps), ca<k> (constant acceleration from the last 2 x k steps), ct<k> (constant "
                        "speed and turn rate from the last 2 x k steps), or best (every cv<k> and ca<k> the model's "
                        "T_in allows, the best on this data named in the output); alone it is scored "
                        "instead of a model, with --model the model is also compared with it")
    p.add_argument("--noise", type=_sigma, default=0.0, metavar="SIGMA",
                   help="add seeded Gaussian noise of SIGMA (the data's units, e.g. 0.05 m) to every observed "
                        "coordinate, for the model and the baseline alike (targets stay clean): a tracker's jitter")
    p.add_argument("--seed", type=int, default=0, help="seed of --noise (default 0)")
    p.add_argument("--domain", choices=sorted(DOMAINS),
                   help="domain for --baseline (default: from the data: us101, or the ETH/UCY "
                        "split named in the path, else eth); with --model it must agree with "
                        "the model's horizons")
    p.add_argument("--split", choices=list(US101_SPLITS), default="test",
                   help="US-101 scenarios to score (default test; ignored for Social-GAN data)")
    p.add_argument("--allow-mismatch", action="store_true",
                   help="score even when the data's rate or units differ from the model's card (experts: the "
                        "windows then span another time than the model assumes)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON to OUT (with the per-file breakdown)")
    p.add_argument("--plot", metavar="OUT.png", help="draw a few scenes (needs matplotlib)")
    p.add_argument("--plot-scenes", type=int, default=4, metavar="N",
                   help="scenes to draw with --plot (default 4)")
    add_max_speed(p)
    add_threads(p)
    p.set_defaults(func=run)
    return p


def _baseline_name(text: str) -> str:
    if text != "best":
        try:
            parse_baseline(text)
        except PishguError as e:
            raise argparse.ArgumentTypeError(f"{e}, or best") from None
    return text


def _sigma(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (v >= 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a noise sigma >= 0 in the data's units, got {text!r}")
    return v


def _breakdown(pred: np.ndarray, windows: Windows, domain: Domain, files: List[Path]) -> List[Dict[str, Any]]:
    """Scores per file of a folder (by the scenes' ``scene_source``), in reading order; a file without
    windows has 0 samples and ADE / FDE None."""
    out = []
    for f in files:
        scenes = [i for i, s in enumerate(windows.scene_source) if s == str(f)]
        if not scenes:
            out.append({"file": str(f), "samples": 0, "scenes": 0, "ade": None, "fde": None})
            continue
        rows = np.concatenate([np.arange(windows.scene_starts[i], windows.scene_starts[i + 1]) for i in scenes])
        out.append({"file": str(f), **score(pred[rows], windows.take_scenes(scenes), domain)})
    return out


def _breakdown_table(files: List[Dict[str, Any]], units: str) -> str:
    names = [Path(f["file"]).name for f in files]
    w = max(len("file"), *(len(n) for n in names))

    def num(v: Any) -> str:
        return f"{v:>8.4f}" if v is not None else f"{'-':>8}"

    lines = [f"  {'file'.ljust(w)}  {'samples':>7}  {'scenes':>6}  {'ADE':>8}  {'FDE':>8}"]
    for name, f in zip(names, files):
        lines.append(f"  {name.ljust(w)}  {f['samples']:>7}  {f['scenes']:>6}  {num(f['ade'])}  {num(f['fde'])}")
    return f"per file ({units}):\n" + "\n".join(lines)


def _no_windows(args: argparse.Namespace, kind: str, domain: Domain) -> DataError:
    length = domain.t_in + domain.t_out
    where = f" of the --split {args.split} scenarios" if kind == "us101" else ""
    return DataError(f"{args.data}: no windows to score{where}: a window is {domain.t_in} + {domain.t_out} = {length} "
                     f"consecutive frames ({length / domain.fps:g} s at {domain.fps:g} Hz) with at least 2 subjects "
                     "present in every one of them (a scene is one graph; the Social-GAN rule); this data has none "
                     f"(a single subject, or tracks shorter than {length} frames?)")


def _table(res: Dict[str, Any], units: str) -> str:
    u = f" {units}" if units else ""
    rows = [("model", str(res["model"])), ("data", str(res["data"])),
            ("domain", str(res["domain"])), ("samples", str(res["samples"])),
            ("scenes", str(res["scenes"]))]
    if "split" in res:
        rows.insert(2, ("split", res["split"]))
    if res.get("noise"):
        rows.append(("noise", f"sigma {res['noise']:g}{u}, seed {res['seed']}"))
    rows += [("ADE", f"{res['ade']:.4f}{u}"), ("FDE", f"{res['fde']:.4f}{u}")]
    for s, v in zip(res.get("rmse_seconds", ()), res.get("rmse", ())):
        rows.append((f"RMSE@{s:g}s", f"{v:.4f}{u}"))
    base = res.get("baseline")
    if base is not None:
        rows.append((f"baseline {base['name']}", f"ADE {base['ade']:.4f}{u}, FDE {base['fde']:.4f}{u}"))
        ade_change, fde_change = _percent(res["ade"], base["ade"]), _percent(res["fde"], base["fde"])
        rows.append(("vs baseline", f"ADE {ade_change}, FDE {fde_change}"))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(w)}  {v}" for k, v in rows)


def _percent(value: float, reference: float) -> str:
    return f"{100.0 * (value / reference - 1.0):+.1f}%"


def _baselines_table(baselines: Dict[str, Dict[str, Any]], best: str, units: str) -> str:
    lines = [f"  {'baseline':<8}  {'ADE':>8}  {'FDE':>8}"]
    for name, r in baselines.items():
        lines.append(f"  {name:<8}  {r['ade']:>8.4f}  {r['fde']:>8.4f}" + ("  <- best" if name == best else ""))
    return f"baselines ({units}):\n" + "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``pishgu-edge eval``: 0 on success, 2 on a usage or data error (message on stderr)."""
    try:
        return _run(args)
    except PishguError as e:
        print(f"pishgu-edge eval: error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.model is None and args.baseline is None:
        raise PishguError("give --model NAME_OR_PATH, --baseline NAME (cv, cv<k>, ca<k>, ct<k>, best), or both")
    if args.plot:
        pyplot()  # fail before the (possibly long) evaluation
    kind = detect_kind(args.data, LABELLED_KINDS)
    model = None
    if args.model is None:
        domain = get_domain(args.domain) if args.domain else default_domain(args.data)
    else:
        options = {} if args.max_speed is None else {"max_speed": args.max_speed}
        model = predictor.Predictor(args.model, threads=args.threads, **options)
        domain = model_domain(model.spec, args.domain)
    windows = load_windows(args.data, domain, split=args.split, check=not args.allow_mismatch)
    if windows.n_samples == 0:
        raise _no_windows(args, kind, domain)
    windows = noisy_windows(windows, args.noise, args.seed)
    baselines: Dict[str, Dict[str, Any]] = {}
    base_name = args.baseline
    if args.baseline == "best":
        base_name, baselines = score_baselines(windows, domain)
    if model is not None:
        pred = predict_windows(model.predict, windows)
    else:
        pred = baseline_predict(base_name, windows.obs, domain.t_out)
    label = str(args.model) if model is not None else (f"best ({base_name})" if baselines else base_name)
    res: Dict[str, Any] = {"model": label, "data": str(args.data),
                           "domain": domain.name, "units": domain.units}
    if kind == "us101":
        res["split"] = args.split
    if args.noise:
        res.update(noise=args.noise, seed=args.seed)
    res.update(score(pred, windows, domain))
    if model is not None and base_name is not None:
        base = baselines.get(base_name) or score(baseline_predict(base_name, windows.obs, domain.t_out), windows,
                                                 domain)
        res["baseline"] = {"name": base_name, **base}
    if baselines:
        res["best_baseline"], res["baselines"] = base_name, baselines
    if Path(args.data).is_dir():
        res["files"] = _breakdown(pred, windows, domain, data_files(args.data, kind))
    print(_table(res, domain.units))
    if baselines:
        print(_baselines_table(baselines, base_name, domain.units))
    if "files" in res:
        print(_breakdown_table(res["files"], domain.units))
    if args.json:
        try:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(res, fh, indent=2)
                fh.write("\n")
        except OSError as e:
            raise PishguError(f"{args.json}: cannot write JSON: {e.strerror or e}") from None
    if args.plot:
        out = plot_scenes(windows, pred, args.plot, n=args.plot_scenes,
                          title=f"{res['model']} on {Path(args.data).name}", units=domain.units)
        print(f"plot written to {out}")
    return 0
