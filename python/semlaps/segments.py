"""Segments as SegConvNet sees them: the network's inputs from a segment table, and the
segments of a live map (incremental QPOS over a voxel map). numpy only, so the runtime
builds them without torch."""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from . import _core
from .classes import NUM_CLASSES


def segconv_inputs(table: dict[str, Any]) -> dict[str, np.ndarray]:
    """features (S, 30): mean class probabilities (21), mean colour in 0..1 (3), centroid
    (3), normal (3); and the geometry every layer uses: centres, normals, covariances,
    neighbours (S, K) int64 with each segment first. A table without probabilities
    (no fused labels yet) gets the uniform distribution."""
    centres = np.asarray(table["centroids"], np.float32)
    s = len(centres)
    probs = table.get("probs")
    if probs is None:
        probs = np.full((s, NUM_CLASSES), 1.0 / NUM_CLASSES, np.float32)
    normals = np.asarray(table["normals"], np.float32)
    colours = np.asarray(table["colors"], np.float32) / 255.0
    features = np.concatenate([np.asarray(probs, np.float32), colours, centres, normals], axis=1)
    covariances = np.asarray(table["covariances"], np.float32)
    if not np.isfinite(covariances).all():
        raise ValueError("segment covariances must be finite")
    return {
        "features": np.ascontiguousarray(features),
        "centres": centres,
        "normals": normals,
        "covariances": covariances,
        "neighbours": np.asarray(table["knn"], np.int64),
    }


class TooFewSegments(ValueError):
    """The map has fewer segments than SegConvNet's K (early in a sequence)."""


class MapSegments:
    """The segments of a map at one moment. The voxel arrays (`voxels`, `centers`,
    `voxel_segment`) are read from the segmenter when first asked for: the pipeline
    refines on every key-frame but needs them only for its outputs. Asking after the
    segmenter has changed raises RuntimeError rather than mixing two moments."""

    def __init__(self, vmap: _core.VoxelMap, qpos: _core.IncrementalQpos, ids: np.ndarray,
                 inputs: dict[str, np.ndarray], counts: np.ndarray):  # fmt: skip
        self.ids = ids  # (S,) the segmenter's stable ids, ascending
        self.inputs = inputs  # SegConvNet's inputs, rows in the order of `ids`
        self.counts = counts  # (S,) voxels per segment
        self._source = (vmap, qpos, qpos.updates)

    @cached_property
    def _voxel_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vmap, qpos, updates = self._source
        if qpos.updates != updates:
            raise RuntimeError("the segments changed after this snapshot was taken; take a new one")
        voxels, seg = qpos.assignments(sort=False)
        centers = ((voxels + 0.5) * vmap.voxel_size).astype(np.float32)
        # Row of each voxel's segment: a lookup table by id (a gather) rather than a binary
        # search per voxel, which was 2 ms for 100k voxels.
        row_of = np.zeros(int(self.ids[-1]) + 1, np.int64)
        row_of[self.ids] = np.arange(len(self.ids))
        return voxels, centers, row_of[seg]

    @property
    def voxels(self) -> np.ndarray:
        """(N, 3) int64 the segmented surface voxels."""
        return self._voxel_arrays[0]

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) float32 their centres."""
        return self._voxel_arrays[1]

    @property
    def voxel_segment(self) -> np.ndarray:
        """(N,) row 0..S-1 of each voxel's segment."""
        return self._voxel_arrays[2]


def map_segments(vmap: _core.VoxelMap, qpos: _core.IncrementalQpos, k: int) -> MapSegments:
    """The segments `qpos` keeps for `vmap`, with their table built from QPOS's running
    statistics and the map's colours and fused probabilities. Raises TooFewSegments
    when there are fewer than `k`."""
    if qpos.segment_count < k:
        raise TooFewSegments(
            f"the map has {qpos.segment_count} segments, fewer than the K = {k} neighbours SegConvNet takes"
        )
    table = qpos.table(vmap, k)
    return MapSegments(vmap, qpos, table["ids"].astype(np.int64), segconv_inputs(table), table["counts"])
