"""Building a semantic voxel map from a sequence, and scoring it against a labelled mesh.

Until the networks exist, labels can come from the dataset itself ("oracle" labels:
its label images as one-hot probabilities), which exercises the mapping on its own.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import _core
from .classes import NUM_CLASSES, nyu40_to_scannet20
from .datasets.base import Dataset, DatasetError
from .evaluation import Scores, confusion_matrix, scores


def one_hot(labels: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """(H, W, C) float32 probabilities putting all mass on each pixel's label."""
    return np.eye(num_classes, dtype=np.float32)[labels]


def integrate_sequence(
    dataset: Dataset,
    voxel_size: float = 0.02,
    oracle_labels: bool = False,
    every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> _core.VoxelMap:
    """Integrates every `every`-th frame of `dataset` into a new map; with
    `oracle_labels`, also fuses the frames' own label images."""
    vmap = _core.VoxelMap(voxel_size=voxel_size)
    for i in range(0, len(dataset), every):
        f = dataset[i]
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        if oracle_labels:
            if f.labels is None:
                raise DatasetError(f"{dataset.name}: frame {f.index} has no labels for --oracle-labels")
            vmap.fuse(one_hot(f.labels), f.depth, f.intrinsics, f.pose)
        if progress is not None:
            progress(1)
    return vmap


def evaluate_on_mesh(
    vmap: _core.VoxelMap,
    vertices: np.ndarray,
    nyu40: np.ndarray,
    radius: float = 0.05,
    mask: np.ndarray | None = None,
) -> tuple[Scores, float]:
    """Scores of the map's labels transferred (nearest labelled voxel within `radius`)
    to the mesh vertices selected by `mask` (all by default), and the share selected.
    Vertices with no labelled voxel in range count as predicted "unlabelled"."""
    t = vmap.transfer_labels(np.ascontiguousarray(vertices, dtype=np.float32), radius=radius)
    keep = np.ones(len(vertices), bool) if mask is None else np.asarray(mask, bool)
    truth = nyu40_to_scannet20(nyu40)
    return scores(confusion_matrix(truth[keep], t["labels"][keep].astype(np.int64))), float(keep.mean())
