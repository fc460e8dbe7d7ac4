"""Import of the authors' released state_dicts (saved on a GPU) onto our module."""
from __future__ import annotations

from pathlib import Path

import torch

from .model import Pishgu, PishguConfig

PAPER_CHECKPOINTS = ("eth", "hotel", "univ", "zara1", "zara2", "virat", "ngsim")


def load_paper_checkpoint(path: str | Path) -> Pishgu:
    """An authors' `.pt` state_dict -> our Pishgu in the faithful configuration, in eval mode."""
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or "fc.weight" not in state:
        raise ValueError(f"{path}: not a Pishgu state_dict (no 'fc.weight')")
    t_in = state["fc.weight"].shape[1] // 4  # fc takes positions and steps: 4 * T_in
    t_out = state["conv2Dd.weight"].shape[0] // 2
    model = Pishgu(PishguConfig.paper(t_in, t_out))
    model.load_state_dict(state, strict=True)
    return model.eval()
