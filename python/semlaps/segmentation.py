"""Over-segmenting meshes from files: read a PLY, run QPOS or Felzenszwalb, score it
against the mesh's labels when it has them, write ScanNet-style `segs.json`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from plyfile import PlyData, PlyParseError

from . import _core
from .classes import nyu40_to_scannet20

METHODS = ("qpos", "felzenszwalb", "supervoxel")


class MeshError(ValueError):
    """A mesh file is missing or unreadable."""


def read_mesh(path: str | Path) -> dict[str, np.ndarray]:
    """vertices (N, 3) float32, faces (M, 3) int32, and `colors` (N, 3) uint8, `labels`,
    `instances` when present."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: file not found")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        vertices = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
        faces = (
            np.stack(ply["face"]["vertex_indices"]).astype(np.int32)
            if ply["face"].count
            else np.zeros((0, 3), np.int32)
        )
    except (OSError, ValueError, KeyError, PlyParseError) as e:
        raise MeshError(f"{path}: not a readable triangle mesh ({e})") from e
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{path}: only triangle faces are supported")
    mesh = {"vertices": vertices, "faces": faces}
    names = {p.name for p in v.properties}
    if {"red", "green", "blue"} <= names:
        mesh["colors"] = rgb8(np.stack([v["red"], v["green"], v["blue"]], axis=1))
    for key in ("label", "instance"):
        if key in names:
            mesh[key + "s"] = np.asarray(v[key]).astype(np.uint32)
    return mesh


def rgb8(colors: np.ndarray) -> np.ndarray:
    """Vertex colours as 8-bit RGB: float colours of at most 1 are taken as 0-1, others as
    0-255; values beyond the range are clipped (a plain cast would wrap or truncate them)."""
    c = colors.astype(np.float64)
    if np.issubdtype(colors.dtype, np.floating) and len(c) and np.nanmax(c) <= 1.0:
        c = c * 255.0
    return np.clip(np.nan_to_num(np.round(c)), 0, 255).astype(np.uint8)


def segment_mesh(
    mesh: dict[str, np.ndarray], method: str = "qpos", size: float = 60.0, use_colors: bool = True, **kwargs: Any
) -> np.ndarray:
    """Segment ids per vertex. QPOS's clean-up also weighs the vertex colours when the
    mesh has them and `use_colors` (the baselines use geometry only)."""
    if method == "qpos":
        if use_colors and "colors" in mesh:
            kwargs.setdefault("colors", mesh["colors"])
        return _core.qpos_mesh(mesh["vertices"], mesh["faces"], expected_size=size, **kwargs)
    if method == "felzenszwalb":
        return _core.felzenszwalb_mesh(mesh["vertices"], mesh["faces"], min_size=max(int(size / 2), 1), **kwargs)
    if method == "supervoxel":
        # Lin et al. take a number of supervoxels: as many as segments of `size` elements.
        count = max(round(len(mesh["vertices"]) / size), 1)
        return _core.supervoxel_mesh(mesh["vertices"], mesh["faces"], count, **kwargs)
    raise ValueError(f"unknown method '{method}', expected one of: {', '.join(METHODS)}")


def score(mesh: dict[str, np.ndarray], segments: np.ndarray) -> dict[str, float] | None:
    """Metrics against the mesh's NYU40 labels (and instances, else label components)."""
    if "labels" not in mesh:
        return None
    classes = nyu40_to_scannet20(mesh["labels"]).astype(np.uint32)
    truth = mesh.get("instances")
    if truth is None:
        truth = _core.label_components(mesh["faces"], classes)
    return _core.segmentation_metrics(segments.astype(np.uint32), truth, classes)


def write_segs_json(path: str | Path, segments: np.ndarray, scene: str, params: dict[str, Any]) -> Path:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps({"params": params, "sceneId": scene, "segIndices": segments.tolist()}))
    tmp.replace(path)
    return path
