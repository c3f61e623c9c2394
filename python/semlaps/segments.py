"""Segments as SegConvNet sees them: the network's inputs from a segment table, and the
segments of a live map (incremental QPOS over a voxel map). numpy only, so the runtime
builds them without torch."""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from . import _core
from .classes import NUM_CLASSES

# The feature columns: mean class probabilities, then the world-frame geometry (colour,
# centroid, normal), then the gravity frame (height above the floor, up component of the
# normal). Models take a prefix: those from before the gravity columns take 30.
PROBS = slice(0, NUM_CLASSES)
WORLD = slice(NUM_CLASSES, NUM_CLASSES + 9)
GRAVITY = slice(NUM_CLASSES + 9, NUM_CLASSES + 11)
HEIGHT, UP_NORMAL = slice(GRAVITY.start, GRAVITY.start + 1), slice(GRAVITY.start + 1, GRAVITY.stop)
FEATURES = NUM_CLASSES + 11
Z_UP = (0.0, 0.0, 1.0)


def floor_height(heights: np.ndarray, up_normals: np.ndarray, counts: np.ndarray) -> float:
    """The floor's height: where the lowest tenth (by voxels) of the upward-facing segments
    lies, which a few stray segments below the floor (noise, a hole) do not move. The
    lowest segment where none faces up."""
    upward = up_normals > 0.9
    if not upward.any():
        return float(heights.min()) if len(heights) else 0.0
    h, w = heights[upward], np.asarray(counts, np.float64)[upward]
    order = np.argsort(h, kind="stable")
    share = np.cumsum(w[order]) / w.sum()
    return float(h[order][min(np.searchsorted(share, 0.1), len(h) - 1)])


class FloorTracker:
    """A live map's floor height for the gravity inputs. It moves only when a new estimate
    lies more than `tolerance` metres away (or the up direction changed): a moved floor
    changes every segment's height, and then SegConvNet re-runs every segment."""

    def __init__(self, tolerance: float = 0.05):
        self.tolerance = tolerance
        self.height: float | None = None
        self.up: tuple[float, ...] | None = None

    def update(
        self, up: tuple[float, float, float], heights: np.ndarray, up_normals: np.ndarray, counts: np.ndarray
    ) -> float:
        """The floor's height along `up`, given the segments' `heights` and `up_normals`."""
        estimate = floor_height(heights, up_normals, counts)
        if self.height is None or tuple(up) != self.up or abs(estimate - self.height) > self.tolerance:
            self.height, self.up = estimate, tuple(up)
        return self.height


def gravity_columns(
    centres: np.ndarray,
    normals: np.ndarray,
    counts: np.ndarray,
    up: tuple[float, float, float] = Z_UP,
    floor: FloorTracker | None = None,
) -> np.ndarray:
    """(S, 2) float32: each segment's height above the floor and its normal's component
    along `up` (the world's unit up direction). The floor comes from `floor`, else is
    estimated from these segments."""
    up_vector = np.asarray(up, np.float32)
    heights = np.asarray(centres, np.float32) @ up_vector
    up_normals = np.asarray(normals, np.float32) @ up_vector
    if floor is not None:
        level = floor.update(up, heights, up_normals, counts)
    else:
        level = floor_height(heights, up_normals, counts)
    return np.stack([heights - np.float32(level), up_normals], axis=1)


def segconv_inputs(
    table: dict[str, Any], up: tuple[float, float, float] = Z_UP, floor: FloorTracker | None = None
) -> dict[str, np.ndarray]:
    """features (S, FEATURES): mean class probabilities (21), mean colour in 0..1 (3),
    centroid (3), normal (3), and the two `gravity_columns`; and the geometry every layer
    uses: centres, normals, covariances, neighbours (S, K) int64 with each segment first. A table without
    probabilities (no fused labels yet) gets the uniform distribution."""
    centres = np.asarray(table["centroids"], np.float32)
    s = len(centres)
    probs = table.get("probs")
    if probs is None:
        probs = np.full((s, NUM_CLASSES), 1.0 / NUM_CLASSES, np.float32)
    normals = np.asarray(table["normals"], np.float32)
    colours = np.asarray(table["colors"], np.float32) / 255.0
    gravity = gravity_columns(centres, normals, np.asarray(table["counts"]), up, floor)
    features = np.concatenate([np.asarray(probs, np.float32), colours, centres, normals, gravity], axis=1)
    covariances = np.asarray(table["covariances"], np.float32)
    if not np.isfinite(covariances).all():
        raise ValueError("segment covariances must be finite")
    return {
        "features": np.ascontiguousarray(features, np.float32),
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


def map_segments(
    vmap: _core.VoxelMap,
    qpos: _core.IncrementalQpos,
    k: int,
    up: tuple[float, float, float] = Z_UP,
    floor: FloorTracker | None = None,
) -> MapSegments:
    """The segments `qpos` keeps for `vmap`, with their table built from QPOS's running
    statistics and the map's colours and fused probabilities (`up` and `floor` as in
    `segconv_inputs`). Raises TooFewSegments when there are fewer than `k`."""
    if qpos.segment_count < k:
        raise TooFewSegments(
            f"the map has {qpos.segment_count} segments, fewer than the K = {k} neighbours SegConvNet takes"
        )
    table = qpos.table(vmap, k)
    inputs = segconv_inputs(table, up, floor)
    return MapSegments(vmap, qpos, table["ids"].astype(np.int64), inputs, table["counts"])
