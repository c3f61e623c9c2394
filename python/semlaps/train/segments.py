"""SegConvNet's training data (`semlaps make-segments`): each scene is mapped by the real
pipeline (LPN on key-frames, Bayesian fusion, incremental QPOS) and its segments are
saved with their inputs, K nearest segments and majority ground-truth class.

Needs no torch (the pipeline runs on onnxruntime). One `<scene>-f<frames>.npz` per snapshot
(the map after part of the sequence, and at its end), each written atomically, and a
`<scene>.done` mark, so an interrupted run resumes by skipping the scenes already done.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .. import _core
from ..classes import NUM_CLASSES, nyu40_to_scannet20
from ..datasets import Dataset, DatasetError, open_dataset
from ..parallel import run_scenes
from ..pipeline import Mapper, MapperConfig
from ..segments import map_segments, segconv_inputs

FORMAT = "semlaps-segments"
VERSION = 1


def ground_truth_mesh(dataset: Dataset) -> dict[str, np.ndarray]:
    """The scene's labelled mesh (vertices, faces, colors, NYU40 labels): the
    generator's for a synthetic sequence, `*_vh_clean_2.labels.ply` in a ScanNet folder."""
    scene = getattr(dataset, "scene", None)
    if scene is not None:
        return scene.gt_mesh()
    root = getattr(dataset, "root", None)
    found = sorted(Path(root).glob("*_vh_clean_2.labels.ply")) if root is not None else []
    if not found:
        raise DatasetError(f"{dataset.name}: no ground-truth mesh (*_vh_clean_2.labels.ply) to label segments with")
    from ..segmentation import read_mesh

    mesh = read_mesh(found[0])
    if "labels" not in mesh:
        raise DatasetError(f"{found[0]}: the mesh has no per-vertex 'label' property")
    mesh.setdefault("colors", np.zeros((len(mesh["vertices"]), 3), np.uint8))
    return mesh


def ground_truth(dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    mesh = ground_truth_mesh(dataset)
    return mesh["vertices"], mesh["labels"]


def majority(classes: np.ndarray, groups: np.ndarray, count: int) -> np.ndarray:
    """The most frequent class > 0 in each group (0 where a group has none)."""
    votes = np.zeros((count, NUM_CLASSES), np.int64)
    np.add.at(votes, (groups, classes), 1)
    votes[:, 0] = 0
    return np.where(votes.max(axis=1) > 0, votes.argmax(axis=1), 0).astype(np.int64)


def scene_segments(
    dataset: Dataset, config: MapperConfig, k: int, snapshots: int = 1, radius: float = 0.05
) -> list[tuple[int, dict[str, np.ndarray]]]:
    """Maps `dataset` and returns its segments after 1/n, 2/n, ... n/n of the frames
    (n = `snapshots`; the pipeline refines partial maps too), each as (frames mapped,
    data): SegConvNet's inputs, `labels` (S,) the majority class of each segment's
    voxels, and per voxel its segment, true class and fused class (for voxel-level
    scores). Snapshots with fewer than `k` segments are left out."""
    vertices, nyu40 = ground_truth(dataset)
    truth_classes = nyu40_to_scannet20(nyu40)
    mapper = Mapper(config.updated({"segconv": False, "frame_labels": False}))  # its inputs are fusion's labels
    if mapper.segments is None:
        raise ValueError("make-segments needs QPOS (qpos: true)")
    at = {round(len(dataset) * (i + 1) / snapshots) for i in range(snapshots)}
    out = []
    for i in range(len(dataset)):
        mapper.step(dataset[i])
        if i + 1 not in at or mapper.segments.segment_count < k:
            continue
        seg = map_segments(mapper.map, mapper.segments, k, mapper.up)
        nearest, _ = _core.nearest_points(vertices, seg.centers, radius)
        truth = np.where(nearest >= 0, truth_classes[np.maximum(nearest, 0)], 0).astype(np.int64)
        # Each voxel's own fused class (a radius under half a voxel reaches only itself).
        fused = mapper.map.transfer_labels(seg.centers, radius=0.49 * config.voxel_size)["labels"]
        data = {
            **seg.inputs,
            "labels": majority(truth, seg.voxel_segment, len(seg.ids)),
            "counts": seg.counts.astype(np.int64),
            "voxel_segment": seg.voxel_segment.astype(np.int64),
            "voxel_truth": truth,
            "voxel_fused": fused.astype(np.int64),
        }
        out.append((i + 1, data))
    return out


def mesh_recipe_segments(dataset: Dataset, config: MapperConfig, k: int, radius: float = 0.05) -> dict[str, np.ndarray]:
    """The paper's offline recipe: QPOS on the scene's ground-truth mesh, each vertex
    taking the fused probabilities of the mapped scene (nearest voxel within `radius`).
    The per-element arrays (`voxel_*`) then hold the mesh vertices."""
    mesh = ground_truth_mesh(dataset)
    mapper = Mapper(config.updated({"segconv": False, "qpos": False, "frame_labels": False}))
    for i in range(len(dataset)):
        mapper.step(dataset[i])
    vertices = np.ascontiguousarray(mesh["vertices"], np.float32)
    faces = np.ascontiguousarray(mesh["faces"], np.int32)
    colors = np.ascontiguousarray(mesh["colors"], np.uint8)
    segments = _core.qpos_mesh(vertices, faces, expected_size=config.segment_size, colors=colors)
    fused = mapper.map.transfer_labels(vertices, radius=radius)
    table = _core.segment_table_mesh(vertices, faces, colors, segments, probs=fused["probs"], k=k)
    truth = nyu40_to_scannet20(mesh["labels"]).astype(np.int64)
    return {
        **segconv_inputs(table),
        "labels": majority(truth, segments.astype(np.int64), len(table["counts"])),
        "counts": table["counts"].astype(np.int64),
        "voxel_segment": segments.astype(np.int64),
        "voxel_truth": truth,
        "voxel_fused": fused["labels"].astype(np.int64),
    }


def save_scene(path: Path, data: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, format=np.array(FORMAT), version=np.array(VERSION), **data)
    os.replace(tmp, path)


def load_scene(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            if str(z["format"]) != FORMAT or int(z["version"]) != VERSION:
                raise ValueError("not a segments file of this version")
            return {name: z[name] for name in z.files if name not in ("format", "version")}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a readable semlaps segments file ({e})") from e


def _one(spec: str, layout: str | None, config: MapperConfig, k: int, snapshots: int, out: Path, recipe: str) -> str:
    dataset = open_dataset(spec, layout)
    done = out / f"{dataset.name}.done"
    if done.exists():
        return f"{dataset.name}: done before"
    written = []
    if recipe == "mesh":
        scenes = [(len(dataset), mesh_recipe_segments(dataset, config, k))]
    else:
        scenes = scene_segments(dataset, config, k, snapshots)
    for frames, data in scenes:
        save_scene(out / f"{dataset.name}-f{frames:05d}.npz", data)
        written.append(f"{len(data['labels'])} after {frames} frames")
    done.write_text("\n".join(written) + "\n")  # the scene is complete: skip it on a rerun
    return f"{dataset.name}: segments " + ", ".join(written)


def make_segments(
    specs: Sequence[str],
    out: Path,
    config: MapperConfig,
    k: int = 64,
    jobs: int = 1,
    layout: str | None = None,
    progress: Callable[[str], None] | None = None,
    snapshots: int = 1,
    recipe: str = "pipeline",
    ray_address: str | None = None,
) -> None:
    """Writes OUT/<scene>-f<frames>.npz (one per snapshot) and OUT/<scene>.done for
    every dataset spec, `jobs` scenes at a time (or as Ray tasks, see `run_scenes`).
    `recipe` "pipeline" takes the live map's segments; "mesh" QPOS on the ground-truth
    mesh (`mesh_recipe_segments`)."""
    if recipe not in ("pipeline", "mesh"):
        raise ValueError(f"recipe must be 'pipeline' or 'mesh', got {recipe!r}")
    out.mkdir(parents=True, exist_ok=True)
    if jobs > 1 or ray_address is not None:
        config = config.updated({"threads": 1})  # the workers share the cores
    scenes = [(spec, (spec, layout, config, k, snapshots, out, recipe)) for spec in specs]
    for message in run_scenes(_one, scenes, jobs, ray_address):
        if progress is not None:
            progress(message)
