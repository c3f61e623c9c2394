"""Writing labelled meshes as binary PLY (the native writer), coloured by RGB or by class."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import _core
from .classes import colorize


def write_mesh(path: str | Path, mesh: dict[str, Any], color_by: str = "rgb") -> Path:
    """Writes `mesh` (vertices, faces, colors, labels[, instances]) to `path`. With
    `color_by="label"` the vertex colours are the ScanNet class colours of the labels."""
    if color_by not in ("rgb", "label"):
        raise ValueError(f"color_by must be 'rgb' or 'label', got {color_by!r}")
    labels = np.ascontiguousarray(mesh["labels"], dtype=np.uint16)
    colors = colorize(labels) if color_by == "label" else mesh["colors"]
    instances = mesh.get("instances")
    _core.write_mesh_ply(
        Path(path),
        np.ascontiguousarray(mesh["vertices"], dtype=np.float32),
        np.ascontiguousarray(mesh["faces"], dtype=np.int32),
        np.ascontiguousarray(colors, dtype=np.uint8),
        labels,
        None if instances is None else np.ascontiguousarray(instances, dtype=np.uint16),
    )
    return Path(path)
