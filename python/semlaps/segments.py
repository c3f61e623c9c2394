"""Segment-level inputs of SegConvNet from a segment table (`_core.segment_table_voxels`
or `_mesh`): numpy only, so the runtime can build them without torch."""

from __future__ import annotations

from typing import Any

import numpy as np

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
