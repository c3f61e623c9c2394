"""ScanNet's export layout (what its SensReader writes, and what `semlaps synth` writes):

    color/{i}.jpg  depth/{i}.png (uint16 mm)  pose/{i}.txt (4x4 camera-to-world)
    intrinsic/intrinsic_depth.txt  [label-nyu40/{i}.png (NYU40 ids)]
    [label-filt/{i}.png (ScanNet's raw category ids, mapped to NYU40 through
     scannetv2-labels.combined.tsv: given, or found in the scene folder or above it)]

Frame numbers are not zero-padded and are sorted numerically. Frames whose pose holds
inf/NaN (ScanNet marks lost tracking that way) are skipped with one warning.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..classes import nyu40_to_scannet20
from .base import (
    DatasetError,
    Frame,
    check_index,
    fit_to_depth,
    load_intrinsics,
    load_pose,
    read_color,
    read_depth,
    read_label_image,
    read_matrix,
    require,
    resize_labels,
)
from .label_map import TSV_NAME, find_label_map, read_label_map

FPS = 30.0


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        if p.suffix.lower() == suffix and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


class ScanNetDataset:
    """Reader of the ScanNet export layout."""

    layout = "scannet"

    def __init__(self, root: str | Path, label_map: str | Path | None = None):
        self.root = Path(root)
        self.name = self.root.name
        for sub in ("color", "depth", "pose", "intrinsic"):
            require(self.root / sub, f"folder '{sub}/' of the ScanNet layout")
        self.intrinsics = load_intrinsics(
            read_matrix(self.root / "intrinsic" / "intrinsic_depth.txt", "depth intrinsics"),
            str(self.root / "intrinsic" / "intrinsic_depth.txt"),
        )
        depth = _numbered(self.root / "depth", ".png")
        color = _numbered(self.root / "color", ".jpg") or _numbered(self.root / "color", ".png")
        labels_dir = self.root / "label-nyu40"
        self.raw_to_nyu40 = None
        if not labels_dir.is_dir() and (self.root / "label-filt").is_dir():
            tsv = Path(label_map) if label_map is not None else find_label_map(self.root)
            if tsv is None:
                raise DatasetError(
                    f"{self.root}: label-filt/ holds ScanNet's raw ids; give the label map "
                    f"({TSV_NAME}, --label-map) to turn them into classes"
                )
            labels_dir = self.root / "label-filt"
            self.raw_to_nyu40 = read_label_map(tsv)
        self.labels_dir = labels_dir
        self.labels = _numbered(labels_dir, ".png") if labels_dir.is_dir() else None
        if not depth:
            raise DatasetError(f"{self.root / 'depth'}: empty sequence (no numbered .png depth images)")
        self._frames: list[tuple[int, Path, Path, np.ndarray]] = []
        skipped = []
        for i in sorted(depth):
            if i not in color:
                raise DatasetError(f"{self.root / 'color'}: no colour image for frame {i} (depth/{i}.png)")
            pose_path = self.root / "pose" / f"{i}.txt"
            m = read_matrix(pose_path, f"pose of frame {i}")
            if not np.isfinite(m).all():
                skipped.append(i)
                continue
            self._frames.append((i, color[i], depth[i], load_pose(m, str(pose_path))))
        if skipped:
            warnings.warn(
                f"{self.root}: skipped {len(skipped)} frame(s) with invalid (inf/NaN) poses: "
                f"{skipped[:10]}{' ...' if len(skipped) > 10 else ''}",
                stacklevel=2,
            )
        if not self._frames:
            raise DatasetError(f"{self.root}: empty sequence (no frame has a valid pose)")

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, index: int) -> Frame:
        i, color_path, depth_path, pose = self._frames[check_index(index, len(self))]
        depth = read_depth(depth_path, 1000.0)
        color = fit_to_depth(read_color(color_path), depth.shape, str(color_path))
        labels = None
        if self.labels is not None:
            if i not in self.labels:
                raise DatasetError(f"{self.labels_dir}: no label image for frame {i}")
            raw = read_label_image(self.labels[i])
            if self.raw_to_nyu40 is not None:
                raw = self.raw_to_nyu40[raw]
            labels = nyu40_to_scannet20(resize_labels(raw, depth.shape))
        return Frame(i, color, depth, self.intrinsics, pose, i / FPS, labels)

    @staticmethod
    def detect(path: Path) -> bool:
        return path.is_dir() and (path / "pose").is_dir() and (path / "intrinsic").is_dir()
