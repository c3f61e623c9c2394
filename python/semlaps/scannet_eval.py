"""`semlaps eval-scannet`: the paper's evaluation over every scene of a split. Each scene
is mapped sequentially (key-frames every 20 frames by default), its labels are moved to
the `*_vh_clean_2.labels.ply` vertices, and per-scene confusion matrices are saved
atomically (3D after Bayesian fusion, 3D after SegConvNet, and 2D on the labelled
key-frames), so an interrupted evaluation resumes where it stopped. The tables sum the
matrices over the scenes, as the benchmark does."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .classes import CLASS_NAMES, NUM_CLASSES
from .datasets import DatasetError, ScanNetDataset, SensDataset
from .evaluation import Scores, confusion_matrix, scores
from .mapping import evaluate_on_mesh
from .parallel import run_scenes
from .pipeline import Mapper, MapperConfig

KINDS = ("fusion", "segconv", "2d")


def read_split(path: str | Path) -> list[str]:
    try:
        names = [line.strip() for line in Path(path).read_text().splitlines() if line.strip()]
    except OSError as e:
        raise ValueError(f"{path}: cannot read the split list ({e.strerror})") from e
    if not names:
        raise ValueError(f"{path}: the split list is empty")
    return names


def scene_folders(scans: str | Path, names: Sequence[str]) -> list[Path]:
    """The folders of the named scenes under `scans`; all must exist."""
    scans = Path(scans)
    missing = [n for n in names if not (scans / n).is_dir()]
    if missing:
        raise ValueError(f"{scans}: no folder for {len(missing)} scene(s) of the split, e.g. {missing[0]}")
    return [scans / n for n in names]


def split_scenes(scans: str | Path, split: str | Path) -> list[Path]:
    """The scene folders under `scans` that the split list names (all must exist)."""
    return scene_folders(scans, read_split(split))


def open_scene(folder: Path, label_map: Path | None = None):
    """A scene folder: ScanNet's export layout, or the raw one with `<scene>.sens`."""
    if (folder / "pose").is_dir():
        return ScanNetDataset(folder, label_map)
    sens = folder / f"{folder.name}.sens"
    if sens.is_file():
        return SensDataset(sens, label_map)
    raise DatasetError(f"{folder}: neither the export layout (color/ depth/ pose/) nor {sens.name}")


def gt_mesh_path(folder: Path) -> Path:
    found = sorted(folder.glob("*_vh_clean_2.labels.ply"))
    if not found:
        raise DatasetError(f"{folder}: no *_vh_clean_2.labels.ply to score against")
    return found[0]


def evaluate_scene(folder: Path, config: MapperConfig, label_map: Path | None = None) -> dict[str, np.ndarray]:
    """The scene's confusion matrices (rows truth, columns prediction) per kind."""
    from .segmentation import read_mesh

    dataset = open_scene(folder, label_map)
    mesh = read_mesh(gt_mesh_path(folder))
    mapper = Mapper(config.updated({"frame_labels": False}))  # the 2D scores are the LPN's own
    cm2d = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for i in range(len(dataset)):
        frame = dataset[i]
        result = mapper.step(frame)
        if result.lpn_labels is not None and frame.labels is not None:
            cm2d += confusion_matrix(frame.labels, result.lpn_labels)
    refined = mapper.refine()
    out = {"2d": cm2d}
    fused, _ = evaluate_on_mesh(mapper.map, mesh["vertices"], mesh["labels"])
    out["fusion"] = fused.confusion
    if refined is not None:
        ref, _ = evaluate_on_mesh(mapper.map, mesh["vertices"], mesh["labels"],
                                  refined=(refined.centers, refined.voxel_labels))  # fmt: skip
        out["segconv"] = ref.confusion
    return out


def _one(name: str, scans: Path, out: Path, config: MapperConfig, label_map: Path | None) -> str:
    path = out / "scenes" / f"{name}.npz"
    if path.is_file():
        return f"{name}: done before"
    result = evaluate_scene(scans / name, config, label_map)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **result)
    os.replace(tmp, path)
    return f"{name}: fusion mIoU {100 * scores(result['fusion']).miou:.1f}" + (
        f", SegConvNet {100 * scores(result['segconv']).miou:.1f}" if "segconv" in result else ""
    )


def evaluate_split(
    scans: Path,
    names: Sequence[str],
    out: Path,
    config: MapperConfig,
    label_map: Path | None = None,
    jobs: int = 1,
    progress: Callable[[str], None] | None = None,
    ray_address: str | None = None,
) -> dict[str, Scores]:
    """Evaluates the scenes (skipping those already saved under `out/scenes/`), `jobs` at
    a time or as Ray tasks (`run_scenes`), and returns the summed scores per kind; writes
    `results.json` and `results.csv`."""
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    scene_folders(scans, names)
    if jobs > 1 or ray_address is not None:
        config = config.updated({"threads": 1})  # the workers share the cores
    scenes = [(name, (name, scans, out, config, label_map)) for name in names]
    for message in run_scenes(_one, scenes, jobs, ray_address):
        if progress is not None:
            progress(message)
    total: dict[str, np.ndarray] = {}
    for n in names:
        with np.load(out / "scenes" / f"{n}.npz") as z:
            for kind in z.files:
                total[kind] = total.get(kind, 0) + z[kind]
    results = {kind: scores(cm) for kind, cm in total.items() if cm.sum() > 0}
    write_results(out, results, len(names))
    return results


def write_results(out: Path, results: dict[str, Scores], scenes: int) -> None:
    report = {"scenes": scenes}
    for kind, s in results.items():
        report[kind] = {"miou": s.miou, "macc": s.macc, "per_class": s.per_class()}
    (out / "results.json").write_text(json.dumps(report, indent=1) + "\n")
    rows = ["kind,metric," + ",".join(CLASS_NAMES[1:]) + ",mean"]
    for kind, s in results.items():
        for metric, values, mean in (("iou", s.iou, s.miou), ("acc", s.accuracy, s.macc)):
            cells = ",".join("" if np.isnan(v) else f"{100 * v:.1f}" for v in values[1:])
            rows.append(f"{kind},{metric},{cells},{100 * mean:.1f}")
    (out / "results.csv").write_text("\n".join(rows) + "\n")


def table(results: dict[str, Scores]) -> str:
    """The paper's table: one row per kind, per-class IoU in ScanNet's order, mIoU, mAcc."""
    short = [n[:6] for n in CLASS_NAMES[1:]]
    lines = [f"{'':10s}" + "".join(f"{n:>7s}" for n in short) + f"{'mIoU':>7s}{'mAcc':>7s}"]
    names = {"fusion": "3D fusion", "segconv": "3D SegCon", "2d": "2D LPN"}
    for kind in KINDS:
        s = results.get(kind)
        if s is None:
            continue
        cells = "".join("      -" if np.isnan(v) else f"{100 * v:7.1f}" for v in s.iou[1:])
        lines.append(f"{names[kind]:10s}{cells}{100 * s.miou:7.1f}{100 * s.macc:7.1f}")
    return "\n".join(lines)
