"""Synthetic scenes in ScanNet's raw folder structure, so that everything a ScanNet user
runs can be run (and tested) without ScanNet:

    ROOT/scannetv2-labels.combined.tsv       raw category id -> NYU40 id
    ROOT/scannetv2_train.txt, _val.txt        the split lists
    ROOT/scans/sceneNNNN_00/sceneNNNN_00.sens                     colour (JPEG) + depth (zlib) + poses
    ROOT/scans/sceneNNNN_00/sceneNNNN_00_2d-label-filt.zip        label-filt/{i}.png, raw ids
    ROOT/scans/sceneNNNN_00/sceneNNNN_00_vh_clean_2.labels.ply    NYU40 label per vertex

Raw ids stand in for ScanNet's: two per NYU40 class (by instance parity), so reading
them needs the label map, as with the real data.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from .datasets.label_map import TSV_NAME
from .datasets.sens_writer import SensWriter
from .synthetic import SyntheticSequence

RAW_BASE = 100  # raw ids are RAW_BASE + 2 * nyu40 + (instance % 2); 0 stays unlabelled


def raw_ids(nyu40: np.ndarray, instance: np.ndarray) -> np.ndarray:
    raw = RAW_BASE + 2 * nyu40.astype(np.uint16) + (instance % 2).astype(np.uint16)
    return np.where(nyu40 > 0, raw, 0).astype(np.uint16)


def write_label_map(path: Path) -> None:
    """A tsv with ScanNet's columns that matter here (`id`, `nyu40id`) and a few others."""
    rows = ["id\traw_category\tcategory\tcount\tnyu40id\tnyu40class"]
    for n in range(1, 41):
        for parity in (0, 1):
            rows.append(f"{RAW_BASE + 2 * n + parity}\tsynthetic {n}.{parity}\tsynthetic {n}\t1\t{n}\tnyu40 {n}")
    path.write_text("\n".join(rows) + "\n")


def scene_name(seed: int) -> str:
    return f"scene{seed:04d}_00"


def write_scene(
    seq: SyntheticSequence,
    folder: Path,
    color_scale: int = 2,
    label_every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Writes `seq` as a raw ScanNet scene folder named after the folder; colour is stored
    `color_scale` times larger than depth (ScanNet's is about twice), label images every
    `label_every` frames."""
    folder.mkdir(parents=True, exist_ok=True)
    name = folder.name
    w, h = seq.width, seq.height
    kc = seq.intrinsics.copy()
    kc[:2] *= color_scale
    labels = zipfile.ZipFile(folder / f"{name}_2d-label-filt.zip", "w", zipfile.ZIP_STORED)
    with labels, SensWriter(folder / f"{name}.sens", (w * color_scale, h * color_scale), (w, h), kc,
                            seq.intrinsics) as sens:  # fmt: skip
        for i in range(len(seq)):
            f = seq.render(i)
            color = f.color
            if color_scale != 1:
                color = np.asarray(Image.fromarray(color).resize((w * color_scale, h * color_scale)))
            sens.add(color, f.depth_mm, f.pose, timestamp_us=round(i * 1e6 / seq.fps))
            if i % label_every == 0:
                raw = Image.fromarray(raw_ids(f.nyu40, f.instance))
                if color_scale != 1:  # ScanNet's label images have the colour size
                    raw = raw.resize((w * color_scale, h * color_scale), Image.Resampling.NEAREST)
                buf = io.BytesIO()
                raw.save(buf, format="PNG")
                labels.writestr(f"label-filt/{i}.png", buf.getvalue())
            if progress is not None:
                progress(1)
    seq.scene.write_gt_mesh(folder / f"{name}_vh_clean_2.labels.ply")
    return folder


def write_tree(
    root: str | Path,
    splits: dict[str, Sequence[int]],
    frames: int = 60,
    width: int = 160,
    height: int = 120,
    sensor: str = "kinect",
    color_scale: int = 2,
    label_every: int = 1,
    progress: Callable[[int], None] | None = None,
) -> dict[str, list[str]]:
    """Writes one scene per seed and `scannetv2_<split>.txt` per split (e.g. {"train":
    [0, 1], "val": [2]}); returns the scene names per split."""
    root = Path(root)
    (root / "scans").mkdir(parents=True, exist_ok=True)
    write_label_map(root / TSV_NAME)
    names: dict[str, list[str]] = {}
    for split, seeds in splits.items():
        names[split] = [scene_name(s) for s in seeds]
        for seed, name in zip(seeds, names[split], strict=True):
            seq = SyntheticSequence(seed=seed, frames=frames, width=width, height=height, sensor=sensor)
            write_scene(seq, root / "scans" / name, color_scale, label_every, progress)
        (root / f"scannetv2_{split}.txt").write_text("".join(f"{n}\n" for n in names[split]))
    return names
