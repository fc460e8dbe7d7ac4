"""Scoring a predictor on windowed data (the ``pishgu-edge eval`` command is ``pishgu_edge.cli.eval``).

``evaluate(predict_fn, windows, domain)`` calls ``predict_fn`` once per scene (one graph per
scene, as the model expects) and returns ADE / FDE (+ RMSE per horizon second for vehicle
domains) over all samples.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from .domains import Domain, get_domain
from .errors import InputError, ModelError
from .metrics import add_noise, ade, baseline_names, baseline_predict, constant_velocity, fde, rmse_at
from .windows import Windows

__all__ = ["predict_windows", "score", "evaluate", "cv_predict_fn", "noisy_windows", "score_baselines"]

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


def noisy_windows(windows: Windows, sigma: float, seed: int = 0) -> Windows:
    """``windows`` with seeded Gaussian noise of ``sigma`` on the observed positions only (the targets stay
    clean): what a tracker does to the histories a model sees. The same (sigma, seed) gives the same noise,
    so a model and the baselines are scored on identical inputs."""
    return dataclasses.replace(windows, obs=add_noise(windows.obs, sigma, seed))


def score_baselines(windows: Windows, domain: Union[Domain, str],
                    names: Optional[Sequence[str]] = None) -> Tuple[str, Dict[str, Dict[str, Any]]]:
    """Every kinematic baseline that the domain's T_in allows (or ``names``) scored on ``windows``:
    (the name with the lowest ADE, {name: score}). The best is chosen on the data being scored, so it is
    the strongest reference a user could have picked without learning."""
    dom = _resolve_domain(domain)
    names = tuple(names) if names is not None else baseline_names(windows.t_in)
    if not names:
        raise InputError("no baselines to score")
    results = {n: score(baseline_predict(n, windows.obs, windows.t_out), windows, dom) for n in names}
    best = min(names, key=lambda n: results[n]["ade"])
    return best, results
