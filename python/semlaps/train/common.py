"""What both training loops share: class weights, the weighted loss, checkpoint files,
and the process group and device of a (possibly `torchrun`-launched) run."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F


class CheckpointError(ValueError):
    """A checkpoint is unreadable or belongs to another model variant."""


def enet_weights(counts: np.ndarray, c: float = 1.02) -> np.ndarray:
    """ENet class weighting 1 / ln(c + p_class), p over the labelled elements; class 0
    (unlabelled) gets weight 0."""
    counts = np.asarray(counts, np.float64).copy()
    counts[0] = 0
    total = counts.sum()
    if total == 0:
        raise ValueError("nothing labelled to compute class weights from")
    w = 1.0 / np.log(c + counts / total)
    w[0] = 0.0
    return w.astype(np.float32)


def weighted_ce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Class-weighted cross-entropy averaged over labelled elements (target 0 ignored);
    0 when nothing is labelled (instead of NaN)."""
    per_element = F.cross_entropy(logits, target, weight=weight, ignore_index=0, reduction="none")
    norm = weight[target].sum()
    return per_element.sum() / norm.clamp(min=1e-6)


def save_checkpoint(path: Path, state: dict[str, Any], fmt: str, version: int = 1) -> None:
    """Written to a temporary file and renamed, so a crash never leaves half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": fmt, "version": version, **state}, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: Path, fmt: str, what: str) -> dict[str, Any]:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise CheckpointError(f"{path}: not a semlaps {what} checkpoint")
    return ckpt


def distributed() -> tuple[int, int]:
    """(rank, world size); joins the process group when launched by torchrun."""
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def device_for(rank: int) -> torch.device:
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", rank))
        torch.cuda.set_device(local)
        return torch.device("cuda", local)
    return torch.device("cpu")


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def one_cycle(optimiser: torch.optim.Optimizer, lr: float, total: int, step: int) -> Any:
    """The one-cycle schedule over `total` steps, positioned at `step`. Rebuilt this way
    on resume, a run may also be given more epochs than it started with."""
    return torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=lr, total_steps=max(total, step + 1), last_epoch=step - 1 if step else -1
    )
