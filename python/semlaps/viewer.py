"""`semlaps view`: a run logged to rerun (the optional `viz` extra): the labelled and
the colour map meshes, the segments, the frames' 2D labels, and, when the run's
sequence is given, the camera path with its colour and depth frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .classes import CLASS_NAMES, colorize
from .datasets.base import Dataset
from .pipeline import read_vertical_axis
from .segmentation import read_mesh


def segment_colours(ids: np.ndarray) -> np.ndarray:
    """A fixed, well-spread colour per segment id."""
    h = (np.asarray(ids, np.uint64) * np.uint64(2654435761)) & np.uint64(0xFFFFFF)
    return np.stack([(h >> np.uint64(s)) & np.uint64(255) for s in (16, 8, 0)], axis=1).astype(np.uint8)


def log_run(run: Path, dataset: Dataset | None = None, every: int = 1, save: Path | None = None) -> dict[str, Any]:
    """Logs the run folder `run` (and `dataset`'s every `every`-th frame) to a viewer it
    spawns, or to the file `save` (.rrd). Returns counts of what was logged."""
    import rerun as rr

    rr.init("semlaps", spawn=save is None)
    if save is not None:
        rr.save(save)
    rr.log("/", rr.AnnotationContext([(c, n, tuple(int(x) for x in colorize(np.array([c]))[0]))
                                      for c, n in enumerate(CLASS_NAMES)]), static=True)  # fmt: skip
    up = read_vertical_axis(run) or "z"
    view = f"RIGHT_HAND_{up[-1].upper()}_{'DOWN' if up.startswith('-') else 'UP'}"
    rr.log("world", getattr(rr.ViewCoordinates, view), static=True)
    logged: dict[str, Any] = {}
    mesh = read_mesh(run / "mesh.ply")
    labels = mesh.get("labels", np.zeros(len(mesh["vertices"]), np.uint32)).astype(np.int64)

    def log_mesh(path: str, colours: np.ndarray) -> None:
        rr.log(path, rr.Mesh3D(vertex_positions=mesh["vertices"], triangle_indices=mesh["faces"],
                               vertex_colors=colours), static=True)  # fmt: skip

    log_mesh("world/map/labels", colorize(labels))
    if (run / "mesh_rgb.ply").is_file():
        log_mesh("world/map/colour", read_mesh(run / "mesh_rgb.ply")["colors"])
    logged["vertices"] = len(mesh["vertices"])
    if (run / "segments.npz").is_file():
        voxel_size = float(yaml.safe_load((run / "config.yaml").read_text()).get("voxel_size", 0.02))
        with np.load(run / "segments.npz") as z:
            centres = (z["voxels"] + 0.5) * voxel_size
            rr.log("world/segments", rr.Points3D(centres, colors=segment_colours(z["segments"]),
                                                 radii=0.5 * voxel_size), static=True)  # fmt: skip
            logged["segments"] = len(np.unique(z["segments"]))
    label_files = sorted((run / "labels").glob("*.png")) if (run / "labels").is_dir() else []
    from PIL import Image

    for f in label_files:
        rr.set_time("frame", sequence=int(f.stem))
        rr.log("world/camera/image/labels", rr.SegmentationImage(np.asarray(Image.open(f))))
    logged["label_images"] = len(label_files)
    frames = 0
    if dataset is not None:
        for i in range(0, len(dataset), every):
            f = dataset[i]
            rr.set_time("frame", sequence=f.index)
            rr.log("world/camera", rr.Transform3D(translation=f.pose[:3, 3], mat3x3=f.pose[:3, :3]))
            h, w = f.depth.shape
            rr.log("world/camera/image", rr.Pinhole(image_from_camera=f.intrinsics, resolution=[w, h]))
            rr.log("world/camera/image/rgb", rr.Image(f.color))
            rr.log("world/camera/image/depth", rr.DepthImage(f.depth, meter=1.0))
            frames += 1
    logged["frames"] = frames
    logged["up"] = up
    return logged
