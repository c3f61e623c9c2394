"""2D evaluation of exported LPNs: per-class IoU and mIoU over the ScanNet-20 classes
(label 0 ignored) of sequential predictions, for several models and view counts at
once (the paper's 2D table: LPN-base, LPN-S, LPN-M3, LPN-M5, LPN-M7)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .classes import CLASS_NAMES, NUM_CLASSES
from .datasets import Dataset
from .evaluation import Scores, confusion_matrix, scores
from .runtime.lpn import LPNRuntime


def variant_name(runtime: LPNRuntime) -> str:
    fusion = runtime.meta["config"]["fusion"]
    if fusion == "none":
        return "LPN-base"
    stem = "LPN" if fusion == "latent" else "MVCNet"
    return f"{stem}-S" if runtime.views == 1 else f"{stem}-M{runtime.views}"


@dataclass
class Variant:
    name: str
    runtime: LPNRuntime
    confusion: np.ndarray = field(default_factory=lambda: np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64))
    ms: list[float] = field(default_factory=list)

    def scores(self) -> Scores:
        return scores(self.confusion)


def evaluate_2d(
    models: Sequence[tuple[Path | None, Sequence[int]]],
    datasets: Sequence[Dataset],
    every: int = 10,
    key_every: int = 20,
    progress: Callable[[int], None] | None = None,
) -> list[Variant]:
    """Runs each (model, view counts) pair over every `every`-th frame of each
    sequence, sequentially (the runtime keeps key-frames every `key_every` frames), and
    accumulates confusion matrices against the frames' labels."""
    variants = []
    for path, views in models:
        for v in views:
            rt = LPNRuntime(path, views=v, key_every=key_every)
            if rt.slots == 0 and v != 1:
                continue
            variants.append(Variant(variant_name(rt), rt))
    for ds in datasets:
        for var in variants:
            var.runtime.reset()
        for i in range(0, len(ds), every):
            frame = ds[i]
            if frame.labels is None:
                raise ValueError(f"{ds.name}: frame {frame.index} has no labels to evaluate against")
            for var in variants:
                pred = var.runtime(frame)
                var.confusion += confusion_matrix(frame.labels, pred.labels)
                var.ms.append(pred.ms)
            if progress is not None:
                progress(1)
    return variants


def table(variants: Sequence[Variant]) -> str:
    """Per-class IoU (%) with one column per variant, then mIoU and median latency."""
    results = [v.scores() for v in variants]
    present = np.zeros(NUM_CLASSES, bool)
    for r in results:
        present |= r.present
    width = max(9, *(len(v.name) + 1 for v in variants))
    lines = [f"{'class':15s}" + "".join(f"{v.name:>{width}s}" for v in variants)]
    for c in np.flatnonzero(present):
        cells = "".join(f"{100 * r.iou[c]:>{width}.1f}" for r in results)
        lines.append(f"{CLASS_NAMES[c]:15s}{cells}")
    lines.append(f"{'mIoU':15s}" + "".join(f"{100 * r.miou:>{width}.1f}" for r in results))
    lines.append(f"{'mAcc':15s}" + "".join(f"{100 * r.macc:>{width}.1f}" for r in results))
    lines.append(f"{'ms / frame':15s}" + "".join(f"{np.median(v.ms):>{width}.1f}" for v in variants))
    return "\n".join(lines)
