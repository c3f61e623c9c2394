"""Training the LPN: loss, class weights, checkpoints, validation, DDP.

Run in one process, or in several with `torchrun --nproc_per_node N -m semlaps.cli
train-lpn ...` (torch DDP; gloo on CPU, nccl on GPUs): each process takes its share of
the samples, gradients are averaged, rank 0 validates, logs and writes checkpoints.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from ..classes import NUM_CLASSES
from ..datasets import Dataset
from ..evaluation import confusion_matrix, scores
from ..models.lpn import LPN, LPNConfig
from ..tone import tone_range
from . import common
from .common import CheckpointError, device_for, distributed, enet_weights, to_device, weighted_ce
from .samples import Augment, MultiViewSamples

CHECKPOINT_FORMAT = "semlaps-lpn-checkpoint"
CHECKPOINT_VERSION = 1


# -- class weights -------------------------------------------------------------------
def label_histogram(datasets: Sequence[Dataset], every: int = 10) -> np.ndarray:
    counts = np.zeros(NUM_CLASSES, np.int64)
    for ds in datasets:
        for i in range(0, len(ds), every):
            labels = ds[i].labels
            if labels is None:
                raise ValueError(f"{ds.name}: frame {i} has no labels")
            counts += np.bincount(labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    return counts


def save_class_weights(path: Path, counts: np.ndarray, weights: np.ndarray) -> None:
    data = {"method": "enet", "counts": counts.tolist(), "weights": [round(float(x), 6) for x in weights]}
    path.write_text(json.dumps(data, indent=1) + "\n")


def load_class_weights(path: Path) -> np.ndarray:
    try:
        w = np.asarray(json.loads(path.read_text())["weights"], np.float32)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a class-weights file ({e})") from e
    if w.shape != (NUM_CLASSES,):
        raise ValueError(f"{path}: expected {NUM_CLASSES} class weights, got {w.size}")
    return w


# -- loss ----------------------------------------------------------------------------
def lpn_loss(
    ref_logits: torch.Tensor,
    own_logits: torch.Tensor,
    labels: torch.Tensor,
    ref: torch.Tensor,
    weight: torch.Tensor,
    aux: float,
    fusion: str,
) -> torch.Tensor:
    """L_sem on the reference view + aux * L_aux on every view's own prediction. A
    single-view model has no fused output: its loss is the mean over all views."""
    own = weighted_ce(own_logits.flatten(0, 1), labels.flatten(0, 1), weight)
    if fusion == "none":
        return own
    ref_labels = labels[torch.arange(len(ref)), ref]
    return weighted_ce(ref_logits, ref_labels, weight) + aux * own


# -- checkpoints ---------------------------------------------------------------------
def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    common.save_checkpoint(path, state, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)


def load_checkpoint(path: Path, expect: LPNConfig | None = None) -> dict[str, Any]:
    """The checkpoint at `path`; CheckpointError if it is not one, or if `expect` is
    given and the checkpoint holds a different variant."""
    ckpt = common.read_checkpoint(path, CHECKPOINT_FORMAT, "LPN")
    config = LPNConfig.from_dict(ckpt["config"])
    if expect is not None and config != expect:
        diff = {k: (v, expect.to_dict()[k]) for k, v in config.to_dict().items() if expect.to_dict()[k] != v}
        detail = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(f"{path}: checkpoint is a {config.name} model, not {expect.name} ({detail})")
    ckpt["config"] = config
    return ckpt


def load_model(path: Path, expect: LPNConfig | None = None) -> LPN:
    return model_of(load_checkpoint(path, expect))


def model_of(ckpt: dict[str, Any]) -> LPN:
    """The model a loaded checkpoint (`load_checkpoint`) holds, in eval mode."""
    model = LPN(ckpt["config"])
    model.load_state_dict(ckpt["model"])
    return model.eval()


def export_metadata(ckpt: dict[str, Any]) -> dict[str, Any]:
    """What an export of a loaded checkpoint records beyond the model: the tone range of
    its training sequences (`semlaps.tone`), which checkpoints from before it lack."""
    return {"tone_range": ckpt["tone_range"]} if "tone_range" in ckpt else {}


def with_warp(model: LPN, warp: str) -> LPN:
    """The same weights with the other re-projection (the warps have no parameters)."""
    other = LPN(LPNConfig.from_dict({**model.config.to_dict(), "warp": warp}))
    other.load_state_dict(model.state_dict())
    return other.eval()


# -- the loop ------------------------------------------------------------------------
@dataclass
class TrainOptions:
    out: Path
    model: LPNConfig = field(default_factory=LPNConfig)
    views: int = 3
    step: int = 20
    window: int = 80
    size: tuple[int, int] = (240, 320)
    crop: tuple[int, int] | None = None
    epochs: int = 20
    batch_size: int = 4
    lr: float = 1e-3
    aux: float = 0.2
    max_steps: int | None = None  # stop early (per run) after this many optimiser steps
    class_weights: Path | None = None
    backbone_weights: Path | None = None
    resume: bool = False
    workers: int = 0
    seed: int = 0
    augment: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


@torch.no_grad()
def validate(model: LPN, samples: MultiViewSamples, device: torch.device, batch_size: int = 4) -> dict[str, Any]:
    """2D scores of the reference-view prediction over `samples` (no augmentation)."""
    model.eval()
    cm = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for batch in DataLoader(samples, batch_size=batch_size):
        b = to_device(batch, device)
        ref_logits, _ = model(b["rgb"], b["depth"], b["k"], b["pose"], b["ref"])
        truth = b["labels"][torch.arange(len(b["ref"])), b["ref"]]
        cm += confusion_matrix(truth.cpu().numpy(), ref_logits.argmax(1).cpu().numpy())
    model.train()
    s = scores(cm)
    return {"miou": s.miou, "macc": s.macc, "per_class": s.per_class()}


def train(options: TrainOptions, train_sets: Sequence[Dataset], val_sets: Sequence[Dataset] = ()) -> dict[str, Any]:
    """Trains (or resumes) and returns the run's history; writes `last.pt`,
    `best.pt` (by validation mIoU, when there is validation data) and `history.json`
    into `options.out`."""
    rank, world = distributed()
    device = device_for(rank)
    torch.manual_seed(options.seed)
    out = Path(options.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    samples = MultiViewSamples(
        train_sets,
        options.views,
        options.step,
        options.window,
        options.size,
        options.crop,
        Augment() if options.augment else None,
        options.seed,
    )
    val = MultiViewSamples(val_sets, options.views, options.step, options.window, options.size) if val_sets else None
    if options.class_weights is not None:
        weights = load_class_weights(options.class_weights)
    else:
        weights = enet_weights(label_histogram(train_sets))
    weight = torch.from_numpy(weights).to(device)
    # The brightness and contrast the net learns from, for the runtime to match (`semlaps.tone`).
    tone = tone_range(train_sets).to_dict() if rank == 0 else None

    model = LPN(options.model, options.backbone_weights).to(device)
    sampler = DistributedSampler(samples, world, rank, shuffle=True, seed=options.seed) if world > 1 else None
    loader = DataLoader(
        samples,
        batch_size=options.batch_size,
        shuffle=sampler is None,
        sampler=sampler,
        num_workers=options.workers,
        drop_last=len(samples) >= options.batch_size * world,
        generator=torch.Generator().manual_seed(options.seed),
    )
    steps_per_epoch = max(len(loader), 1)
    total = options.epochs * steps_per_epoch
    optimiser = torch.optim.Adam(model.parameters(), lr=options.lr)
    start_epoch, step, history = 0, 0, []
    last = out / "last.pt"
    if options.resume:
        ckpt = load_checkpoint(last, options.model)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        start_epoch, step, history = ckpt["epoch"], ckpt["step"], ckpt["history"]
    schedule = common.one_cycle(optimiser, options.lr, total, step)
    net: torch.nn.Module = DistributedDataParallel(model) if world > 1 else model
    best = max((h["val"]["miou"] for h in history if h.get("val")), default=-math.inf)
    run_steps = 0
    for epoch in range(start_epoch, options.epochs):
        samples.set_epoch(epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
        net.train()
        losses, seen, started = [], 0, time.perf_counter()
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{options.epochs}", unit="batch", disable=rank != 0)
        stop = False
        for batch in bar:
            b = to_device(batch, device)
            ref_logits, own_logits = net(b["rgb"], b["depth"], b["k"], b["pose"], b["ref"])
            loss = lpn_loss(ref_logits, own_logits, b["labels"], b["ref"], weight, options.aux, options.model.fusion)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if step < total - 1:
                schedule.step()
            step += 1
            run_steps += 1
            losses.append(loss.item())
            seen += len(b["ref"]) * world
            rate = seen / (time.perf_counter() - started)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", samples_s=f"{rate:.1f}")
            if options.max_steps is not None and run_steps >= options.max_steps:
                stop = True
                break
        bar.close()
        # An epoch cut short by max_steps is run again from its start on resume.
        complete = not stop or len(losses) == steps_per_epoch
        record: dict[str, Any] = {"epoch": epoch + 1, "step": step, "loss": float(np.mean(losses)) if losses else None}
        if rank == 0:
            if val is not None:
                record["val"] = validate(model, val, device)
                print(f"epoch {epoch + 1}: loss {record['loss']:.4f}, val mIoU {100 * record['val']['miou']:.1f}")
            history.append(record)
            state = {
                "config": options.model.to_dict(),
                "model": model.state_dict(),
                "optimizer": optimiser.state_dict(),
                "epoch": epoch + 1 if complete else epoch,
                "step": step,
                "history": history,
                "options": options.to_dict(),
                "class_weights": weights.tolist(),
                "tone_range": tone,
            }
            save_checkpoint(last, state)
            if val is not None and record["val"]["miou"] > best:
                best = record["val"]["miou"]
                save_checkpoint(out / "best.pt", state)
            (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
        if world > 1:
            dist.barrier()
        if stop:
            break
    if world > 1:
        dist.destroy_process_group()
    return {"history": history, "steps": step}
