"""`python -m export train`: train a Pishgu model on ETH/UCY (one leave-one-out split) or US-101.

Seeded and reproducible (one seed -> one result on a given machine and thread count), a tqdm bar
with loss and validation ADE, best-on-validation checkpointing, resumable (``--resume`` picks up
``last.pt`` of the run folder: model, optimizer, scheduler, RNG, epoch, history), and at the end
the best-validation checkpoint is exported to ONNX with a model card whose ``metrics`` hold the
validation and test ADE/FDE measured through the exported file in onnxruntime, one call per scene.

Validation is the split's ``val/`` folder for ETH/UCY and the validation scenarios for US-101;
test numbers are measured and reported, never used to choose anything.

Python API (used by the tests): :class:`TrainOptions`, :func:`fit`, :func:`export_model`,
:func:`onnx_scores`, :func:`load_data`.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import shlex
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from pishgu_edge.card import INPUT_NAME, OUTPUT_NAME, ModelSpec
from pishgu_edge.datasets import Windows, sgan_windows, us101_windows
from pishgu_edge.domains import ETH_UCY_SPLITS, Domain, get_domain
from pishgu_edge.metrics import ade, constant_velocity, fde, rmse_at

from .data import Augment, SceneBatcher
from .model import FRAMES, Pishgu, PishguConfig, conv_rows, count_parameters, step_displacements

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data"
US101_CSV = "ngsim_us101_commonroad/us101_scenarios.csv"
LOSSES = ("l2", "l2sum", "mse", "smoothl1")
SCHEDULES = ("none", "cosine", "onecycle", "step")
MAX_PARAMETERS = 150_000
# Per-domain defaults of the CLI (the shipped recipe): US-101 has ~10x fewer scenes per epoch.
DOMAIN_DEFAULTS = {"eth_ucy": {"epochs": 60, "batch_scenes": 64},
                   "us101": {"epochs": 100, "batch_scenes": 8}}


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------
@dataclass
class TrainOptions:
    epochs: int = 60
    lr: float = 3e-3
    batch_scenes: int = 64
    seed: int = 0
    frame: str = "heading"
    cv_residual: bool = True
    output_activation: bool = False
    augment: str = "rotate,reflect"  # comma list of rotate, reflect; or "none"
    aug_scale: float = 0.0
    aug_translate: float = 0.0
    aug_noise: float = 0.0
    loss: str = "l2"
    huber_beta: float = 0.1
    weight_decay: float = 0.0
    schedule: str = "cosine"
    warmup_epochs: int = 0
    clip: float = 1.0
    ema: float = 0.0  # exponential moving average of weights (0 = off); validated and exported
    threads: int = 1
    interaction: int = 0  # neighbour-interaction hidden width (0 = off); needs frame heading
    interaction_range: float = 10.0
    interaction_step_scale: float = 1.0

    def model_config(self, t_in: int, t_out: int) -> PishguConfig:
        return PishguConfig(t_in=t_in, t_out=t_out, frame=self.frame, cv_residual=self.cv_residual,
                            output_activation=self.output_activation, interaction=self.interaction,
                            interaction_range=self.interaction_range,
                            interaction_step_scale=self.interaction_step_scale)

    def augmenter(self) -> Augment:
        parts = {p.strip() for p in self.augment.split(",") if p.strip()} - {"none"}
        unknown = parts - {"rotate", "reflect"}
        if unknown:
            raise ValueError(f"--augment: unknown part(s) {sorted(unknown)}; use rotate, reflect or none")
        return Augment(rotate="rotate" in parts, reflect="reflect" in parts, scale=self.aug_scale,
                       translate=self.aug_translate, noise=self.aug_noise)

    def check(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}")
        if self.epochs < 1 or self.batch_scenes < 1 or not self.lr > 0:
            raise ValueError("epochs and batch_scenes must be >= 1 and lr > 0")
        if self.interaction < 0 or not self.interaction_range > 0:
            raise ValueError("--interaction must be >= 0 and --interaction-range > 0")
        if self.interaction and self.frame != "heading":
            raise ValueError("--interaction needs --frame heading")
        self.augmenter()


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
def subsample_scenes(w: Windows, max_scenes: Optional[int]) -> Windows:
    """At most ``max_scenes`` scenes, evenly spread over ``w`` (all when None)."""
    if not max_scenes or w.n_scenes <= max_scenes:
        return w
    idx = np.unique(np.linspace(0, w.n_scenes - 1, max_scenes).round().astype(np.int64))
    return w.take_scenes(idx)


def load_data(domain: str, split: Optional[str], data_root: Path = DEFAULT_DATA,
              max_scenes: Optional[int] = None) -> Tuple[Domain, Dict[str, Windows], str]:
    """(Domain, {"train", "val", "test": Windows}, description of the data)."""
    data_root = Path(data_root)
    if domain == "eth_ucy":
        if split not in ETH_UCY_SPLITS:
            raise ValueError(f"--split must be one of {ETH_UCY_SPLITS} for eth_ucy, got {split!r}")
        dom = get_domain(split)
        base = data_root / "eth_ucy" / split
        sets = {p: sgan_windows(base / p, dom.t_in, dom.t_out) for p in ("train", "val", "test")}
        desc = (f"ETH/UCY (Social-GAN release) leave-one-out split {split}: train on "
                f"eth_ucy/{split}/train, select on eth_ucy/{split}/val, test on eth_ucy/{split}/test")
    elif domain == "us101":
        dom = get_domain("us101")
        csv = data_root / US101_CSV
        sets = {p: us101_windows(csv, split=p, t_in=dom.t_in, t_out=dom.t_out)
                for p in ("train", "val", "test")}
        desc = ("NGSIM US-101 as converted by CommonRoad (us101_scenarios.csv), split by scenario: "
                "18 train, 4 val (US101-6/18/25/29), 5 test (US101-4/10/13/21/27) scenarios; "
                "15 -> 25 steps at 10 Hz, windows every 5 steps")
    else:
        raise ValueError(f"domain must be eth_ucy or us101, got {domain!r}")
    sets = {k: subsample_scenes(v, max_scenes) for k, v in sets.items()}
    return dom, sets, desc


# --------------------------------------------------------------------------------------------
# Fast training forward: the same function and parameters as Pishgu.forward, channels-last
# --------------------------------------------------------------------------------------------
# Every feature map after the first convolution is one column wide, so each stride-2 convolution
# is a matrix product over pairs of rows and the 7x7 spatial attention a banded H x H product
# (the same observation export/onnx_export.py builds its graph on). On this CPU the tiny NCHW
# convolutions' backward dominates a step; this path is several times faster. `fit` checks it
# against the module's own forward before training.
def _pairs(h: torch.Tensor, conv: torch.nn.Conv2d, rows_out: int) -> torch.Tensor:
    """Stride-2 (2 x 1) convolution on a channels-last map h (n, H, C) -> (n, rows_out, C_out)."""
    n, _, c = h.shape
    x = h[:, :2 * rows_out].reshape(n, rows_out, 2, c).transpose(2, 3).reshape(n, rows_out, 2 * c)
    return F.linear(x, conv.weight.reshape(conv.out_channels, -1), conv.bias)


def _cbam_fast(h: torch.Tensor, cbam) -> torch.Tensor:
    """CBAM on a channels-last map h (n, H, C) with one column."""
    mlp = cbam.ChannelGate.mlp
    gate = mlp(h.mean(1)) + mlp(h.amax(1))
    h = h * torch.sigmoid(gate)[:, None, :]
    sp = cbam.SpatialGate.spatial
    n, rows, _ = h.shape
    pooled = torch.cat([h.amax(2), h.mean(2)], 1)  # (n, 2H): [max rows..., mean rows...]
    k = sp.conv.weight[0, :, :, 3]  # (2, 7): the only column a one-column map meets
    j = torch.arange(rows)
    off = j[:, None] - j[None, :] + 3  # input row j, output row h -> kernel row j - h + 3
    band = (off >= 0) & (off <= 6)
    a = k[:, off.clamp(0, 6)] * band.to(k.dtype)  # (2, H_in, H_out)
    s = (pooled @ a.reshape(2 * rows, rows)).reshape(n, 1, rows)
    bn = sp.bn
    s = F.batch_norm(s, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                     bn.training, bn.momentum, bn.eps)
    if bn.training:
        bn.num_batches_tracked.add_(1)
    return h * torch.sigmoid(s.reshape(n, rows, 1))


def fast_steps(model: Pishgu, x, disp, frame_index=None, n_frames=None, extra=None):
    c, n, slope = model.config, x.shape[0], model.config.negative_slope
    f = F.leaky_relu(model.fc(torch.cat([x.reshape(n, -1), disp.reshape(n, -1)], 1)), slope)
    g = model.conv1(f, frame_index, n_frames)
    if extra is not None:  # the interaction term (Pishgu.interaction_term), as in Pishgu.steps
        g = g + extra
    g = F.leaky_relu(g, slope).reshape(n, c.t_in, 2)
    h1, h2, _ = conv_rows(c.t_in)
    # conv2Da (2 x 2, stride 2) on channels [disp, g]: patch order (channel, row, column).
    m = torch.stack([disp, g], 1)[:, :, :2 * h1].reshape(n, 2, h1, 2, 2).permute(0, 2, 1, 3, 4)
    wa = model.conv2Da
    h = F.linear(m.reshape(n, h1, 8), wa.weight.reshape(wa.out_channels, -1), wa.bias)
    h = _cbam_fast(F.leaky_relu(h, slope), model.cbam1)
    h = _cbam_fast(F.leaky_relu(_pairs(h, model.conv2Db, h2), slope), model.cbam2)
    h = _cbam_fast(F.leaky_relu(_pairs(h, model.conv2Dc, 1), slope), model.cbam3)
    wd = model.conv2Dd
    out = F.linear(h[:, 0], wd.weight.reshape(wd.out_channels, -1), wd.bias)
    if c.output_activation:
        out = F.leaky_relu(out, slope)
    return out.reshape(n, c.t_out, 2)


def fast_forward(model: Pishgu, positions, frame_index=None, n_frames=None):
    """Pishgu.forward with :func:`fast_steps` (same parameters, buffers and result)."""
    x, undo = model.to_frame(positions)
    disp = step_displacements(x)
    extra = model.interaction_term(positions, frame_index, n_frames)
    steps = fast_steps(model, x, disp, frame_index, n_frames, extra)
    if model.config.cv_residual:
        steps = steps + disp[:, -1:]
    return model.from_frame(steps.cumsum(1), undo, positions)


def check_fast_forward(model: Pishgu, batch, tol: float = 1e-4) -> float:
    """Max relative difference of fast_forward vs the module (train mode, buffers restored)."""
    state = copy.deepcopy(model.state_dict())
    was = model.training
    model.train()
    with torch.no_grad():
        a = model(batch.obs, batch.frame_index, batch.n_frames)
        model.load_state_dict(state)
        b = fast_forward(model, batch.obs, batch.frame_index, batch.n_frames)
        model.load_state_dict(state)
    model.train(was)
    err = float((a - b).abs().max() / a.abs().max().clamp_min(1.0))
    if err > tol:
        raise AssertionError(f"fast training forward differs from Pishgu.forward by {err:.2e}")
    return err


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def loss_fn(pred: torch.Tensor, true: torch.Tensor, kind: str, beta: float = 0.1) -> torch.Tensor:
    if kind in ("l2", "l2sum"):
        d = torch.sqrt(((pred - true) ** 2).sum(-1) + 1e-9)  # (n, T)
        return d.mean() if kind == "l2" else d.sum(1).mean()
    if kind == "mse":
        return ((pred - true) ** 2).sum(-1).mean()
    if kind == "smoothl1":
        return F.smooth_l1_loss(pred, true, beta=beta, reduction="none").sum(-1).mean()
    raise ValueError(kind)


@torch.no_grad()
def predict_torch(model: Pishgu, w: Windows, chunk_scenes: int = 512) -> np.ndarray:
    """Eval-mode predictions for all samples of ``w`` (scenes batched with a frame index)."""
    was = model.training
    model.eval()
    out = []
    batcher = SceneBatcher(w, batch_scenes=chunk_scenes, shuffle=False)
    for b in batcher:
        out.append(model(b.obs, b.frame_index, b.n_frames).numpy())
    model.train(was)
    return np.concatenate(out).astype(np.float32)


def scores(pred: np.ndarray, w: Windows, dom: Domain) -> Dict[str, Any]:
    res: Dict[str, Any] = {"ade": ade(pred, w.fut), "fde": fde(pred, w.fut), "samples": w.n_samples,
                           "scenes": w.n_scenes}
    if dom.rmse_seconds:
        res["rmse"] = rmse_at(pred, w.fut, dom.fps, list(dom.rmse_seconds))
        res["rmse_seconds"] = list(dom.rmse_seconds)
    return res


def cv_scores(w: Windows, dom: Domain) -> Dict[str, Any]:
    return scores(constant_velocity(w.obs, w.t_out).astype(np.float32), w, dom)


def _scheduler(opt, o: TrainOptions, steps_per_epoch: int):
    """Stepped once per optimizer step."""
    total = o.epochs * steps_per_epoch
    warm = o.warmup_epochs * steps_per_epoch
    if o.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=o.lr, total_steps=total, pct_start=0.3)

    def factor(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        if o.schedule == "none":
            return 1.0
        t = (step - warm) / max(1, total - warm)
        if o.schedule == "cosine":
            return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))
        return 0.1 ** int(t * 3)  # "step": three equal stages, x0.1 each

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


@dataclass
class FitResult:
    model: Pishgu  # the best-validation weights, eval mode
    best_epoch: int
    best_val: Dict[str, Any]
    history: List[Dict[str, Any]]
    seconds: float
    run_dir: Path


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def fit(o: TrainOptions, train_w: Windows, val_w: Windows, dom: Domain, run_dir: Path,
        resume: bool = False, progress: bool = True, log=print,
        stop_after: Optional[int] = None) -> FitResult:
    """Train, validating every epoch; keeps ``run_dir/last.pt`` and ``run_dir/best.pt``.

    ``stop_after`` ends this call after that many epochs in total (the schedule still spans
    ``o.epochs``), as an interruption would; ``resume=True`` continues from ``last.pt``.
    """
    o.check()
    torch.set_num_threads(max(1, int(o.threads)))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(o.seed)
    gen = torch.Generator().manual_seed(o.seed + 1)
    model = Pishgu(o.model_config(dom.t_in, dom.t_out))
    n_par = count_parameters(model)
    if n_par > MAX_PARAMETERS:
        raise ValueError(f"{n_par} parameters > {MAX_PARAMETERS}")
    ema = copy.deepcopy(model).eval() if o.ema > 0 else None
    opt = torch.optim.AdamW(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
    batcher = SceneBatcher(train_w, o.batch_scenes, shuffle=True, generator=gen)
    sched = _scheduler(opt, o, len(batcher))
    aug = o.augmenter()
    start_epoch, history = 0, []
    best: Dict[str, Any] = {"ade": math.inf}
    best_epoch = -1
    elapsed = 0.0
    last = run_dir / "last.pt"
    if not (resume and last.exists()):
        (run_dir / "history.jsonl").unlink(missing_ok=True)
    if resume and last.exists():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        if ck["options"] != asdict(o):
            diff = {k: (ck["options"].get(k), v) for k, v in asdict(o).items() if ck["options"].get(k) != v}
            log(f"warning: resuming with changed options (checkpoint, now): {diff}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        if ema is not None and ck.get("ema") is not None:
            ema.load_state_dict(ck["ema"])
        start_epoch, history = ck["epoch"] + 1, ck["history"]
        best, best_epoch, elapsed = ck["best_val"], ck["best_epoch"], ck["seconds"]
        log(f"resumed from {last} at epoch {start_epoch}")
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=o.epochs, initial=start_epoch, desc=f"train {dom.name}", unit="ep",
                   dynamic_ncols=True, file=sys.stderr)
    check_fast_forward(model, batcher.batch_of(torch.arange(min(8, batcher.n_scenes))))
    model.train()
    for epoch in range(start_epoch, o.epochs if stop_after is None else min(o.epochs, stop_after)):
        t0 = time.perf_counter()
        total, count = 0.0, 0
        for b in batcher:
            b = aug(b, gen)
            pred = fast_forward(model, b.obs, b.frame_index, b.n_frames)
            loss = loss_fn(pred, b.fut, o.loss, o.huber_beta)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if o.clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), o.clip)
            opt.step()
            sched.step()
            if ema is not None:
                with torch.no_grad():
                    for pe, pm in zip(ema.state_dict().values(), model.state_dict().values()):
                        if pe.dtype.is_floating_point:
                            pe.mul_(o.ema).add_(pm.detach(), alpha=1 - o.ema)
                        else:
                            pe.copy_(pm)
            total += loss.item() * len(b.obs)
            count += len(b.obs)
        judged = ema if ema is not None else model
        val = scores(predict_torch(judged, val_w), val_w, dom)
        elapsed += time.perf_counter() - t0
        row = {"epoch": epoch, "loss": total / max(1, count), "val_ade": val["ade"],
               "val_fde": val["fde"], "lr": opt.param_groups[0]["lr"], "seconds": elapsed}
        history.append(row)
        improved = val["ade"] < best["ade"]
        if improved:
            best, best_epoch = val, epoch
            _save(run_dir / "best.pt", {"model": judged.state_dict(), "config": judged.config.to_dict(),
                                        "epoch": epoch, "val": val, "options": asdict(o)})
        _save(last, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "generator": gen.get_state(),
                     "torch_rng": torch.get_rng_state(), "ema": None if ema is None else ema.state_dict(),
                     "epoch": epoch, "history": history, "best_val": best, "best_epoch": best_epoch,
                     "seconds": elapsed, "options": asdict(o), "config": model.config.to_dict()})
        with open(run_dir / "history.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(row) + "\n")
        if bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.4f}", val_ade=f"{val['ade']:.4f}",
                            best=f"{best['ade']:.4f}@{best_epoch}")
            bar.update(1)
    if bar is not None:
        bar.close()
    ck = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=False)
    best_model = Pishgu(PishguConfig(**ck["config"]))
    best_model.load_state_dict(ck["model"])
    return FitResult(best_model.eval(), ck["epoch"], ck["val"], history, elapsed, run_dir)


# --------------------------------------------------------------------------------------------
# Export and scoring through onnxruntime
# --------------------------------------------------------------------------------------------
def onnx_predict_fn(path: Path, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, threads)
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return lambda obs: sess.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(obs, np.float32)})[0]


def onnx_scores(path: Path, w: Windows, dom: Domain, threads: int = 1) -> Dict[str, Any]:
    """Scores of the ONNX file at ``path`` on ``w``, one onnxruntime call per scene."""
    from pishgu_edge.evaluate import evaluate

    res = evaluate(onnx_predict_fn(path, threads), w, dom)
    return {k: v for k, v in res.items()}


def export_model(model: Pishgu, spec: ModelSpec, out: Path, sets: Dict[str, Windows], dom: Domain,
                 extra_metrics: Optional[Dict[str, Any]] = None, threads: int = 1) -> ModelSpec:
    """Export ``model`` to ``out``, measure val and test through the file, rewrite its card."""
    import onnx

    from .onnx_export import attach_card, export

    out = Path(out)
    export(model, spec, out)
    metrics: Dict[str, Any] = dict(extra_metrics or {})
    for part in ("val", "test"):
        if part in sets and sets[part].n_samples:
            metrics[part] = onnx_scores(out, sets[part], dom, threads)
            metrics[f"cv_{part}"] = cv_scores(sets[part], dom)
    metrics["measured_with"] = "the exported ONNX file in onnxruntime (CPU), one call per scene"
    spec = ModelSpec(**{**asdict(spec), "metrics": metrics})
    proto = onnx.load(str(out))
    onnx.save(attach_card(proto, spec), str(out))
    return spec


def coordinates_text(frame: str, dataset: str) -> str:
    if frame == "heading":
        return (f"{dataset}; any frame works: the model is rotation- and translation-invariant by "
                "construction (each subject is seen in its own heading frame)")
    if frame == "last":
        return f"{dataset}; translation-invariant (offsets from each subject's last position)"
    return f"{dataset}, absolute coordinates as in the training data"


def make_spec(o: TrainOptions, model: Pishgu, dom: Domain, domain_arg: str, split: Optional[str],
              data_desc: str, command: str, name: str, variant: str) -> ModelSpec:
    if domain_arg == "eth_ucy":
        dataset, src = "ETH/UCY world frame, metres", f"ETH/UCY (Social-GAN release), leave-one-out split {split}"
    else:
        dataset = "CommonRoad US-101 local frame, metres"
        src = "NGSIM US-101 (CommonRoad conversion), train scenarios"
    return ModelSpec(
        name=name, domain=dom.name, t_in=dom.t_in, t_out=dom.t_out, fps=dom.fps, units=dom.units,
        coordinates=coordinates_text(o.frame, dataset),
        source=f"trained by pishgu-edge on {src}; architecture after Pishgu (Noghre, Katariya et al., "
               "ICCPS 2023)",
        licence="Apache-2.0", parameters=count_parameters(model), variant=variant, data=data_desc,
        split=split or "us101 scenario split (train/val/test)", train_command=command,
        notes=("options: " + json.dumps(asdict(o), sort_keys=True)))


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
_D = TrainOptions()


def _bool(s: str) -> bool:
    v = str(s).strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def add_cli(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("train", help="train a Pishgu model and export it to ONNX",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domain", required=True, choices=["eth_ucy", "us101"])
    p.add_argument("--split", choices=list(ETH_UCY_SPLITS), help="ETH/UCY leave-one-out split")
    p.add_argument("--data-root", default=str(DEFAULT_DATA), help="folder holding eth_ucy/ and "
                   "ngsim_us101_commonroad/ (default ../shared/data)")
    p.add_argument("--epochs", type=int, help="default 60 (eth_ucy) / 100 (us101)")
    p.add_argument("--lr", type=float, default=_D.lr)
    p.add_argument("--batch-scenes", type=int, help="scenes per step, default 64 (eth_ucy) / 8 (us101)")
    p.add_argument("--seed", type=int, default=_D.seed)
    p.add_argument("--frame", choices=list(FRAMES), default=_D.frame)
    p.add_argument("--cv-residual", type=_bool, default=_D.cv_residual, metavar="BOOL")
    p.add_argument("--output-activation", type=_bool, default=_D.output_activation, metavar="BOOL")
    p.add_argument("--augment", default=_D.augment,
                   help="scene-level augmentation: comma list of rotate, reflect, or none")
    p.add_argument("--aug-scale", type=float, default=_D.aug_scale, help="random scale 1 +- S")
    p.add_argument("--aug-translate", type=float, default=_D.aug_translate, help="random shift sigma")
    p.add_argument("--aug-noise", type=float, default=_D.aug_noise, help="input noise sigma")
    p.add_argument("--loss", choices=list(LOSSES), default=_D.loss,
                   help="l2: mean L2 displacement (ADE); l2sum: summed over steps; mse; smoothl1")
    p.add_argument("--huber-beta", type=float, default=_D.huber_beta)
    p.add_argument("--weight-decay", type=float, default=_D.weight_decay, help="AdamW decoupled decay")
    p.add_argument("--schedule", choices=list(SCHEDULES), default=_D.schedule)
    p.add_argument("--warmup-epochs", type=int, default=_D.warmup_epochs)
    p.add_argument("--clip", type=float, default=_D.clip, help="gradient norm clip (0 = off)")
    p.add_argument("--ema", type=float, default=_D.ema, help="weight EMA decay per step (0 = off)")
    p.add_argument("--threads", type=int, default=_D.threads)
    p.add_argument("--interaction", type=int, default=_D.interaction, metavar="H",
                   help="neighbour-interaction term of hidden width H (0 = off, the paper's network)")
    p.add_argument("--interaction-range", type=float, default=_D.interaction_range, metavar="R",
                   help="interaction distance scale in metres (weights exp(-d / R))")
    p.add_argument("--interaction-step-scale", type=float, default=_D.interaction_step_scale, metavar="S",
                   help="factor on the relative last step fed to the interaction term (default 1)")
    p.add_argument("--max-scenes", type=int, help="use at most N scenes of each part (tiny runs)")
    p.add_argument("--run-dir", help="checkpoints and history (default runs/<name>_s<seed>)")
    p.add_argument("--out", help="ONNX file to write (default <run-dir>/<name>.onnx)")
    p.add_argument("--name", help="model name (default the split, or us101)")
    p.add_argument("--variant", default="edge", help="variant name for the card (default edge)")
    p.add_argument("--resume", action="store_true", help="continue from <run-dir>/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", help="also write the final metrics as JSON here")
    p.set_defaults(func=run)
    return p


def options_from_args(args: argparse.Namespace) -> TrainOptions:
    values = {f.name: getattr(args, f.name) for f in fields(TrainOptions)}
    for k, v in DOMAIN_DEFAULTS.get(args.domain, {}).items():
        if values.get(k) is None:
            values[k] = v
    return TrainOptions(**values)


def command_of(args: argparse.Namespace) -> str:
    """The canonical command line that reproduces this run (every training option explicit)."""
    parts = ["python", "-m", "export", "train", "--domain", args.domain]
    if args.split:
        parts += ["--split", args.split]
    o = options_from_args(args)
    for f in fields(TrainOptions):
        if f.name == "threads":
            continue
        parts += ["--" + f.name.replace("_", "-"), str(getattr(o, f.name))]
    if args.max_scenes:
        parts += ["--max-scenes", str(args.max_scenes)]
    return " ".join(shlex.quote(p) for p in parts)


def run(args: argparse.Namespace) -> int:
    if args.domain == "eth_ucy" and not args.split:
        print("python -m export train: error: --domain eth_ucy needs --split", file=sys.stderr)
        return 2
    o = options_from_args(args)
    try:
        o.check()
    except ValueError as e:
        print(f"python -m export train: error: {e}", file=sys.stderr)
        return 2
    name = args.name or (args.split if args.domain == "eth_ucy" else "us101")
    run_dir = Path(args.run_dir) if args.run_dir else ROOT / "runs" / f"{name}_s{o.seed}"
    out = Path(args.out) if args.out else run_dir / f"{name}.onnx"
    dom, sets, desc = load_data(args.domain, args.split, Path(args.data_root), args.max_scenes)
    print(f"{name}: train {sets['train'].n_samples} samples / {sets['train'].n_scenes} scenes, "
          f"val {sets['val'].n_samples} / {sets['val'].n_scenes}, test {sets['test'].n_samples} / "
          f"{sets['test'].n_scenes}", file=sys.stderr)
    res = fit(o, sets["train"], sets["val"], dom, run_dir, resume=args.resume,
              progress=not args.no_progress, log=lambda m: print(m, file=sys.stderr))
    command = command_of(args)
    spec = make_spec(o, res.model, dom, args.domain, args.split, desc, command, name, args.variant)
    extra = {"best_epoch": res.best_epoch, "epochs": o.epochs, "train_seconds": round(res.seconds, 1),
             "threads": o.threads, "seed": o.seed}
    spec = export_model(res.model, spec, out, sets, dom, extra, threads=1)
    m = spec.metrics
    summary = {"name": name, "out": str(out), "best_epoch": res.best_epoch,
               "train_seconds": round(res.seconds, 1), "parameters": spec.parameters,
               "val": m["val"], "test": m["test"], "cv_val": m["cv_val"], "cv_test": m["cv_test"],
               "command": command}
    line = (f"{name}: best epoch {res.best_epoch}, val ADE/FDE {m['val']['ade']:.4f}/{m['val']['fde']:.4f} "
            f"(CV {m['cv_val']['ade']:.4f}/{m['cv_val']['fde']:.4f}), test {m['test']['ade']:.4f}/"
            f"{m['test']['fde']:.4f} (CV {m['cv_test']['ade']:.4f}/{m['cv_test']['fde']:.4f}), "
            f"{res.seconds:.0f} s -> {out}")
    print(line)
    with open(run_dir / "result.json", "w", encoding="utf-8") as fh:
        json.dump(summary, fh, indent=2)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    return 0
