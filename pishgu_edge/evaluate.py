"""Scoring a predictor on windowed data, and the ``pishgu-edge eval`` subcommand.

``evaluate(predict_fn, windows, domain)`` calls ``predict_fn`` once per scene (one graph per
scene, as the model expects) and returns ADE / FDE (+ RMSE per horizon second for vehicle
domains) over all samples.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence, Union

import numpy as np

from .datasets import US101_SPLITS, Windows, default_domain, detect_kind, load_windows
from .domains import DOMAINS, Domain, get_domain
from .errors import InputError, ModelError, PishguError
from .metrics import ade, constant_velocity, fde, rmse_at

__all__ = ["predict_windows", "score", "evaluate", "cv_predict_fn", "model_domain", "plot_scenes", "add_cli",
           "run"]

PredictFn = Callable[[np.ndarray], Any]


def predict_windows(predict_fn: PredictFn, windows: Windows) -> np.ndarray:
    """Call ``predict_fn(obs)`` once per scene (obs float32 (n, T_in, 2)); returns the
    predictions of all samples, float32 (N, T_out, 2), in the windows' order."""
    out = np.empty(windows.fut.shape, dtype=np.float32)
    for sc in windows.scenes():
        pred = np.asarray(predict_fn(sc.obs))
        want = sc.fut.shape
        if pred.shape != want:
            raise ModelError(f"predictor returned shape {pred.shape} for scene {sc.index} "
                             f"({sc.source}, frame {sc.first_frame}); expected {want}")
        out[windows.scene_slice(sc.index)] = pred
    return out


def _resolve_domain(domain: Optional[Union[Domain, str]]) -> Optional[Domain]:
    if domain is None or isinstance(domain, Domain):
        return domain
    return get_domain(domain)


def score(pred: np.ndarray, windows: Windows, domain: Optional[Union[Domain, str]] = None,
          fps: Optional[float] = None, rmse_seconds: Optional[Sequence[float]] = None) -> Dict[str, Any]:
    """Metrics of predictions ``pred`` (N, T_out, 2) against ``windows.fut``.

    Returns ``{"samples", "scenes", "ade", "fde"}`` and, when there are RMSE horizons (the
    domain's ``rmse_seconds``, non-empty for vehicles, or ``rmse_seconds`` given), ``"rmse"`` (a
    list, one per second) and ``"rmse_seconds"``. ``fps`` defaults to the domain's.
    """
    dom = _resolve_domain(domain)
    if rmse_seconds is None:
        rmse_seconds = dom.rmse_seconds if dom is not None else ()
    if fps is None and dom is not None:
        fps = dom.fps
    if windows.n_samples == 0:
        raise InputError("no samples to evaluate (the data produced no windows)")
    res: Dict[str, Any] = {"samples": windows.n_samples, "scenes": windows.n_scenes,
                           "ade": ade(pred, windows.fut), "fde": fde(pred, windows.fut)}
    if len(rmse_seconds):
        if fps is None:
            raise InputError("RMSE horizons need a frame rate: give a domain or fps")
        res["rmse"] = rmse_at(pred, windows.fut, fps, list(rmse_seconds))
        res["rmse_seconds"] = [float(s) for s in rmse_seconds]
    return res


def evaluate(predict_fn: PredictFn, windows: Windows, domain: Optional[Union[Domain, str]] = None,
             fps: Optional[float] = None, rmse_seconds: Optional[Sequence[float]] = None) -> Dict[str, Any]:
    """Score ``predict_fn`` (called once per scene) on ``windows``; see :func:`score`."""
    return score(predict_windows(predict_fn, windows), windows, domain, fps, rmse_seconds)


def cv_predict_fn(t_out: int) -> PredictFn:
    """The constant-velocity baseline as a predict_fn."""
    return lambda obs: constant_velocity(obs, t_out)


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------
def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PishguError("--plot needs matplotlib, an optional dependency: pip install matplotlib") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_scenes(windows: Windows, pred: np.ndarray, out: Union[str, Path], n: int = 4,
                title: str = "", units: str = "") -> Path:
    """Draw ``n`` scenes (evenly spread over the data) to ``out`` (PNG): observed (solid), true
    future (dashed) and predicted (dotted) paths of every subject."""
    plt = _pyplot()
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
                    "(a file or folder, e.g. eth_ucy/zara1/test) or the US-101 CSV: ADE/FDE, "
                    "and RMSE per horizon second for vehicles. One predict call per scene.")
    p.add_argument("--model", help="bundled model name or path to an .onnx file")
    p.add_argument("--data", required=True, help="Social-GAN .txt file or folder, or US-101 CSV")
    p.add_argument("--baseline", choices=["cv"],
                   help="score constant velocity instead of a model (no --model)")
    p.add_argument("--domain", choices=sorted(DOMAINS),
                   help="domain for --baseline (default: from the data: us101, or the ETH/UCY "
                        "split named in the path, else eth); with --model it must agree with "
                        "the model's horizons")
    p.add_argument("--split", choices=list(US101_SPLITS), default="test",
                   help="US-101 scenarios to score (default test; ignored for Social-GAN data)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON to OUT")
    p.add_argument("--plot", metavar="OUT.png", help="draw a few scenes (needs matplotlib)")
    p.add_argument("--plot-scenes", type=int, default=4, metavar="N",
                   help="scenes to draw with --plot (default 4)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="onnxruntime intra-op threads (default 1)")
    p.set_defaults(func=run)
    return p


def model_domain(spec, override: Optional[str] = None) -> Domain:
    """The Domain to score a model (its ``ModelSpec``) with: its metadata's horizons, rate and
    units, its domain's RMSE horizons. ``override`` names a domain that must agree with the
    model's horizons and rate (PishguError otherwise)."""
    name = spec.domain if isinstance(spec.domain, str) else getattr(spec.domain, "name", str(spec.domain))
    if override is not None:
        dom = get_domain(override)
        if (dom.t_in, dom.t_out) != (int(spec.t_in), int(spec.t_out)) or dom.fps != float(spec.fps):
            raise PishguError(f"--domain {override} ({dom.t_in} -> {dom.t_out} at {dom.fps:g} FPS) "
                              f"does not match model {spec.name} ({spec.t_in} -> {spec.t_out} at "
                              f"{float(spec.fps):g} FPS)")
        return dom
    base = DOMAINS.get(name)
    if base is not None:
        return dataclasses.replace(base, t_in=int(spec.t_in), t_out=int(spec.t_out),
                                   fps=float(spec.fps), units=str(spec.units))
    return Domain(name=name, t_in=int(spec.t_in), t_out=int(spec.t_out), fps=float(spec.fps),
                  units=str(spec.units), view="unknown", subjects="unknown", frame_subjects=(0, 0))


def _table(res: Dict[str, Any], units: str) -> str:
    u = f" {units}" if units else ""
    rows = [("model", str(res["model"])), ("data", str(res["data"])),
            ("domain", str(res["domain"])), ("samples", str(res["samples"])),
            ("scenes", str(res["scenes"])), ("ADE", f"{res['ade']:.4f}{u}"),
            ("FDE", f"{res['fde']:.4f}{u}")]
    if "split" in res:
        rows.insert(2, ("split", res["split"]))
    for s, v in zip(res.get("rmse_seconds", ()), res.get("rmse", ())):
        rows.append((f"RMSE@{s:g}s", f"{v:.4f}{u}"))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(w)}  {v}" for k, v in rows)


def run(args: argparse.Namespace) -> int:
    """``pishgu-edge eval``: 0 on success, 2 on a usage or data error (message on stderr)."""
    try:
        return _run(args)
    except PishguError as e:
        print(f"pishgu-edge eval: error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if (args.model is None) == (args.baseline is None):
        raise PishguError("give either --model NAME_OR_PATH or --baseline cv")
    if args.plot:
        _pyplot()  # fail before the (possibly long) evaluation
    kind = detect_kind(args.data)
    if args.baseline == "cv":
        domain = get_domain(args.domain) if args.domain else default_domain(args.data)
        predict_fn = cv_predict_fn(domain.t_out)
        model_name = "cv"
    else:
        from pishgu_edge.predictor import Predictor  # lazy: the runtime's ONNX side

        predictor = Predictor(args.model, threads=args.threads)
        domain = model_domain(predictor.spec, args.domain)
        predict_fn = predictor.predict
        model_name = str(args.model)
    windows = load_windows(args.data, domain, split=args.split)
    pred = predict_windows(predict_fn, windows)
    res: Dict[str, Any] = {"model": model_name, "data": str(args.data), "domain": domain.name,
                           "units": domain.units}
    if kind == "us101":
        res["split"] = args.split
    res.update(score(pred, windows, domain))
    print(_table(res, domain.units))
    if args.json:
        try:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(res, fh, indent=2)
                fh.write("\n")
        except OSError as e:
            raise PishguError(f"{args.json}: cannot write JSON: {e.strerror or e}") from None
    if args.plot:
        out = plot_scenes(windows, pred, args.plot, n=args.plot_scenes,
                          title=f"{model_name} on {Path(args.data).name}", units=domain.units)
        print(f"plot written to {out}")
    return 0
