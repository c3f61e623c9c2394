"""Building a semantic voxel map from a sequence, and scoring it against a labelled mesh.

Class probabilities come from a *labeller* (a function of the frame): the LPN runtime's,
or the dataset's own (`oracle_labeller`: its label images as one-hot probabilities),
which exercises the mapping on its own. `semlaps.pipeline` is the full real-time path.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import _core
from .classes import NUM_CLASSES, nyu40_to_scannet20
from .datasets.base import Dataset, DatasetError, Frame
from .evaluation import Scores, confusion_matrix, scores

Labeller = Callable[[Frame], np.ndarray]
"""Frame -> (h, w, 21) float32 class probabilities (any resolution)."""


def one_hot(labels: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """(H, W, C) float32 probabilities putting all mass on each pixel's label."""
    return np.eye(num_classes, dtype=np.float32)[labels]


def oracle_labeller(frame: Frame) -> np.ndarray:
    if frame.labels is None:
        raise DatasetError(f"frame {frame.index} has no label image for oracle labels")
    return one_hot(frame.labels)


def integrate_sequence(
    dataset: Dataset,
    voxel_size: float = 0.02,
    labeller: Labeller | None = None,
    every: int = 1,
    label_every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> _core.VoxelMap:
    """Integrates every `every`-th frame of `dataset` into a new map and, on every
    `label_every`-th of those, fuses the `labeller`'s probabilities."""
    vmap = _core.VoxelMap(voxel_size=voxel_size)
    for n, i in enumerate(range(0, len(dataset), every)):
        f = dataset[i]
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        if labeller is not None and n % label_every == 0:
            vmap.fuse(labeller(f), f.depth, f.intrinsics, f.pose)
        if progress is not None:
            progress(1)
    return vmap


def evaluate_on_mesh(
    vmap: _core.VoxelMap,
    vertices: np.ndarray,
    nyu40: np.ndarray,
    radius: float = 0.05,
    mask: np.ndarray | None = None,
    refined: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[Scores, float]:
    """Scores of the map's labels transferred (nearest labelled voxel within `radius`)
    to the mesh vertices selected by `mask` (all by default), and the share selected.
    Vertices with no labelled voxel in range count as predicted "unlabelled".
    `refined` (voxel centres, labels), e.g. SegConvNet's, replace the fused labels
    where a refined voxel is in range."""
    points = np.ascontiguousarray(vertices, dtype=np.float32)
    predicted = vmap.transfer_labels(points, radius=radius)["labels"].astype(np.int64)
    if refined is not None:
        from .pipeline import labels_at

        predicted = labels_at(refined[0], np.asarray(refined[1], np.int64), points, radius, fallback=predicted)
    keep = np.ones(len(vertices), bool) if mask is None else np.asarray(mask, bool)
    truth = nyu40_to_scannet20(nyu40)
    return scores(confusion_matrix(truth[keep], predicted[keep])), float(keep.mean())
