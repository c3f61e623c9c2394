"""Training SegConvNet on the scenes `semlaps make-segments` wrote.

Several scenes form a batch (their segments concatenated, neighbour indices offset per
scene). Each scene is augmented with a random rotation about the vertical axis and a
random shift, applied alike to centres, normals, covariances and the xyz and normal
input features (the gravity features, height above the floor and up normal, stay as they
are: the turn is about the vertical and the shift horizontal). Validation scores every
surface voxel by its segment's prediction. Run in one process or under `torchrun` (DDP),
as for the LPN.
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
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from ..classes import NUM_CLASSES
from ..evaluation import confusion_matrix, scores
from ..models.segconv import SegConvConfig, SegConvNet
from ..segments import FEATURES, WORLD, gravity_columns
from . import common
from .common import CheckpointError, device_for, distributed, enet_weights, weighted_ce
from .segments import load_scene

CHECKPOINT_FORMAT = "semlaps-segconv-checkpoint"
GEOMETRY = ("features", "centres", "normals", "covariances", "neighbours")
XYZ, NORMAL = slice(WORLD.start + 3, WORLD.start + 6), slice(WORLD.start + 6, WORLD.stop)


def load_scenes(folders: Sequence[Path], k: int, width: int = FEATURES) -> list[dict[str, np.ndarray]]:
    """Every scene file in `folders`, with neighbour lists cut to the `k` nearest and the
    first `width` feature columns. Files from before the gravity columns get them, for
    z up (as in ScanNet and the synthetic scenes)."""
    scenes = []
    for folder in folders:
        files = sorted(Path(folder).glob("*.npz"))
        if not files:
            raise ValueError(f"{folder}: no scene files (*.npz from semlaps make-segments)")
        for f in files:
            s = load_scene(f)
            if s["neighbours"].shape[1] < k:
                raise ValueError(f"{f}: holds {s['neighbours'].shape[1]} neighbours per segment, fewer than K = {k}")
            s["neighbours"] = np.ascontiguousarray(s["neighbours"][:, :k])
            if s["features"].shape[1] == WORLD.stop:
                gravity = gravity_columns(s["centres"], s["normals"], s["counts"])
                s["features"] = np.concatenate([s["features"], gravity], axis=1)
            s["features"] = np.ascontiguousarray(s["features"][:, :width], np.float32)
            s["name"] = np.array(f.stem)
            scenes.append(s)
    return scenes


def rotate_scene(scene: dict[str, np.ndarray], angle: float, shift: np.ndarray) -> dict[str, np.ndarray]:
    """The scene turned by `angle` about the vertical (z) axis and moved by `shift`."""
    c, s = math.cos(angle), math.sin(angle)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)
    out = dict(scene)
    out["centres"] = scene["centres"] @ r.T + shift
    out["normals"] = scene["normals"] @ r.T
    out["covariances"] = r @ scene["covariances"] @ r.T
    f = scene["features"].copy()
    f[:, XYZ] = f[:, XYZ] @ r.T + shift
    f[:, NORMAL] = f[:, NORMAL] @ r.T
    out["features"] = f
    return out


class SceneSet(Dataset):
    def __init__(self, scenes: list[dict[str, np.ndarray]], augment: bool, seed: int = 0):
        self.scenes, self.augment, self.seed, self.epoch = scenes, augment, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        scene = self.scenes[i]
        if not self.augment:
            return scene
        rng = np.random.default_rng((self.seed, self.epoch, i))
        shift = np.append(rng.uniform(-2.0, 2.0, 2), 0.0).astype(np.float32)
        return rotate_scene(scene, rng.uniform(0, 2 * math.pi), shift)


def collate(scenes: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """Scenes concatenated into one batch; neighbour indices offset per scene."""
    out: dict[str, Any] = {}
    offsets = np.cumsum([0] + [len(s["labels"]) for s in scenes])
    for name in (*GEOMETRY, "labels"):
        parts = [s[name] + offsets[i] if name == "neighbours" else s[name] for i, s in enumerate(scenes)]
        out[name] = torch.from_numpy(np.concatenate(parts))
    return out


@dataclass
class SegConvTrainOptions:
    out: Path
    model: SegConvConfig = field(default_factory=SegConvConfig)
    k: int = 64
    epochs: int = 100
    batch_size: int = 12  # scenes per batch
    lr: float = 5e-4
    augment: bool = True
    resume: bool = False
    seed: int = 0
    max_steps: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


def load_segconv(path: Path) -> tuple[SegConvNet, int]:
    """The model in a checkpoint and the K it was trained with."""
    ckpt = common.read_checkpoint(path, CHECKPOINT_FORMAT, "SegConvNet")
    model = SegConvNet(SegConvConfig(**ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), int(ckpt["k"])


@torch.no_grad()
def validate(model: SegConvNet, scenes: Sequence[dict[str, np.ndarray]], device: torch.device) -> dict[str, Any]:
    """Voxel-level scores: every surface voxel takes its segment's predicted class;
    `fused` scores the voxels' own fused labels (Bayesian fusion alone) alike."""
    model.eval()
    cm = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    cm_fused = np.zeros_like(cm)
    for scene in scenes:
        b = {k: v.to(device) for k, v in collate([scene]).items()}
        pred = model(*(b[k] for k in GEOMETRY)).argmax(1).cpu().numpy()
        cm += confusion_matrix(scene["voxel_truth"], pred[scene["voxel_segment"]])
        cm_fused += confusion_matrix(scene["voxel_truth"], scene["voxel_fused"])
    model.train()
    s, f = scores(cm), scores(cm_fused)
    return {"miou": s.miou, "macc": s.macc, "fused_miou": f.miou, "per_class": s.per_class()}


def train_segconv(
    options: SegConvTrainOptions, train_folders: Sequence[Path], val_folders: Sequence[Path] = ()
) -> dict[str, Any]:
    """Trains (or resumes) SegConvNet; writes `last.pt`, `best.pt` (by validation mIoU)
    and `history.json` into `options.out`."""
    rank, world = distributed()
    device = device_for(rank)
    torch.manual_seed(options.seed)
    out = Path(options.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    width = options.model.in_features
    scenes = load_scenes(train_folders, options.k, width)
    val = load_scenes(val_folders, options.k, width) if val_folders else []
    counts = np.bincount(np.concatenate([s["labels"] for s in scenes]), minlength=NUM_CLASSES)
    weight = torch.from_numpy(enet_weights(counts)).to(device)
    data = SceneSet(scenes, options.augment, options.seed)
    sampler = DistributedSampler(data, world, rank, shuffle=True, seed=options.seed) if world > 1 else None
    per_rank = max(1, options.batch_size // world)
    loader = DataLoader(
        data,
        batch_size=per_rank,
        shuffle=sampler is None,
        sampler=sampler,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(options.seed),
    )
    model = SegConvNet(options.model).to(device)
    steps_per_epoch = max(len(loader), 1)
    total = options.epochs * steps_per_epoch
    optimiser = torch.optim.Adam(model.parameters(), lr=options.lr)
    start_epoch, step, history = 0, 0, []
    last = out / "last.pt"
    if options.resume:
        ckpt = common.read_checkpoint(last, CHECKPOINT_FORMAT, "SegConvNet")
        if SegConvConfig(**ckpt["config"]) != options.model or ckpt["k"] != options.k:
            raise CheckpointError(f"{last}: the checkpoint holds another SegConvNet variant or K")
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        start_epoch, step, history = ckpt["epoch"], ckpt["step"], ckpt["history"]
    schedule = common.one_cycle(optimiser, options.lr, total, step)
    net: torch.nn.Module = DistributedDataParallel(model) if world > 1 else model
    best = max((h["val"]["miou"] for h in history if h.get("val")), default=-math.inf)
    run_steps, stop = 0, False
    bar = tqdm(total=total, initial=step, desc="train-segconv", unit="step", disable=rank != 0)
    for epoch in range(start_epoch, options.epochs):
        data.set_epoch(epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
        net.train()
        losses, started = [], time.perf_counter()
        for batch in loader:
            b = {k: v.to(device) for k, v in batch.items()}
            loss = weighted_ce(net(*(b[k] for k in GEOMETRY)), b["labels"], weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if step < total - 1:
                schedule.step()
            step += 1
            run_steps += 1
            losses.append(loss.item())
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(losses[-20:]):.3f}")
            if options.max_steps is not None and run_steps >= options.max_steps:
                stop = True
                break
        complete = not stop or len(losses) == steps_per_epoch
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "step": step,
            "loss": float(np.mean(losses)) if losses else None,
            "seconds": time.perf_counter() - started,
        }
        if rank == 0:
            # Validating every epoch of a 100-epoch run would cost more than training.
            every = max(1, options.epochs // 20)
            if val and ((epoch + 1) % every == 0 or epoch + 1 == options.epochs):
                record["val"] = validate(model, val, device)
                bar.write(
                    f"epoch {epoch + 1}: loss {record['loss']:.4f}, val mIoU {100 * record['val']['miou']:.1f} "
                    f"(fusion alone {100 * record['val']['fused_miou']:.1f})"
                )
            history.append(record)
            state = {
                "config": asdict(options.model),
                "k": options.k,
                "model": model.state_dict(),
                "optimizer": optimiser.state_dict(),
                "epoch": epoch + 1 if complete else epoch,
                "step": step,
                "history": history,
                "options": options.to_dict(),
            }
            common.save_checkpoint(last, state, CHECKPOINT_FORMAT)
            if record.get("val") and record["val"]["miou"] > best:
                best = record["val"]["miou"]
                common.save_checkpoint(out / "best.pt", state, CHECKPOINT_FORMAT)
            (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
        if world > 1:
            dist.barrier()
        if stop:
            break
    bar.close()
    if world > 1:
        dist.destroy_process_group()
    return {"history": history, "steps": step}
