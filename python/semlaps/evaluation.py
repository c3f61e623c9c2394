"""Segmentation metrics over the ScanNet-20 classes (label 0 is ignored in the truth)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .classes import CLASS_NAMES, NUM_CLASSES


def confusion_matrix(truth: np.ndarray, pred: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """(C, C) counts, rows = truth, columns = prediction; truth 0 (unlabelled) is ignored."""
    truth = np.asarray(truth).ravel().astype(np.int64)
    pred = np.asarray(pred).ravel().astype(np.int64)
    if truth.shape != pred.shape:
        raise ValueError(f"truth has {truth.size} labels but prediction has {pred.size}")
    for name, a in (("truth", truth), ("prediction", pred)):
        if a.size and (a.min() < 0 or a.max() >= num_classes):
            raise ValueError(f"{name} labels must lie in 0..{num_classes - 1}, got {a.min()}..{a.max()}")
    keep = truth != 0
    return np.bincount(truth[keep] * num_classes + pred[keep], minlength=num_classes**2).reshape(
        num_classes, num_classes
    )


@dataclass(frozen=True)
class Scores:
    """Per-class IoU and accuracy (NaN for classes absent from the truth), and their means."""

    iou: np.ndarray
    accuracy: np.ndarray
    miou: float
    macc: float
    present: np.ndarray
    confusion: np.ndarray | None = None  # the counts the scores came from

    def per_class(self) -> dict[str, dict[str, float]]:
        return {
            CLASS_NAMES[c]: {"iou": float(self.iou[c]), "acc": float(self.accuracy[c])}
            for c in np.flatnonzero(self.present)
        }


def scores(confusion: np.ndarray) -> Scores:
    """IoU = TP / (TP + FP + FN) and accuracy = TP / (TP + FN) per class; the means run
    over the classes present in the truth (class 0 excluded)."""
    cm = np.asarray(confusion, dtype=np.float64)
    tp = np.diag(cm)
    truth = cm.sum(axis=1)
    predicted = cm.sum(axis=0)
    present = truth > 0
    present[0] = False
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(present, tp / (truth + predicted - tp), np.nan)
        acc = np.where(present, tp / truth, np.nan)
    if not present.any():
        raise ValueError("the ground truth has no labelled element")
    miou, macc = float(np.nanmean(iou[present])), float(np.nanmean(acc[present]))
    return Scores(iou, acc, miou, macc, present, np.asarray(confusion, np.int64))


class FrameLabelScores:
    """2D scores of a run's label images against the frames' own labels, added frame by
    frame (`add(frame, result)`, e.g. as `pipeline.run`'s `on_frame`): the map's labels
    seen from every frame, and the labeller's own (the LPN's) on the key-frames. Pixels
    without depth or without a true label are left out; frames without labels too."""

    def __init__(self, num_classes: int = NUM_CLASSES):
        self.map = np.zeros((num_classes, num_classes), np.int64)
        self.labeller = np.zeros((num_classes, num_classes), np.int64)
        self.num_classes = num_classes

    def add(self, frame: Any, result: Any) -> None:
        if frame.labels is None:
            return
        truth = np.where(frame.depth > 0, frame.labels, 0)
        if result.labels is not None:
            self.map += confusion_matrix(truth, result.labels, self.num_classes)
        if result.lpn_labels is not None:
            self.labeller += confusion_matrix(truth, result.lpn_labels, self.num_classes)

    def report(self, labeller: str) -> str:
        """Lines for a terminal; empty when nothing was scored."""
        lines = []
        if self.labeller.any():
            s = scores(self.labeller)
            lines.append(f"  {labeller}, key-frames: mIoU {100 * s.miou:.1f}  mAcc {100 * s.macc:.1f}")
        if self.map.any():
            s = scores(self.map)
            unlabelled = self.map[:, 0].sum() / self.map.sum()
            lines.append(
                f"  the map seen from every frame: mIoU {100 * s.miou:.1f}  mAcc {100 * s.macc:.1f}"
                f"  ({100 * unlabelled:.0f} % of the pixels not labelled yet)"
            )
        return "\n".join(["2D scores against the frames' labels:", *lines]) if lines else ""
