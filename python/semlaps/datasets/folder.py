"""A plain folder layout: `images/` (colour), `depth/` (uint16 mm PNG), `poses.txt` (one
flattened row-major 4x4 camera-to-world matrix per line, in file-name order) and `K.txt`
(3x3 intrinsics for both images), as in the HoloLens sequence in ../shared.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import (
    DatasetError,
    Frame,
    check_index,
    fit_to_depth,
    load_intrinsics,
    load_pose,
    read_color,
    read_depth,
    read_matrix,
    require,
)

FPS = 30.0
_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


class FolderDataset:
    """Reader of the images/ + depth/ + poses.txt + K.txt layout."""

    layout = "folder"

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.name = self.root.name
        images_dir = require(self.root / "images", "folder 'images/'")
        depth_dir = require(self.root / "depth", "folder 'depth/'")
        self.intrinsics = load_intrinsics(
            read_matrix(self.root / "K.txt", "intrinsics K.txt"), str(self.root / "K.txt")
        )
        images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        depths = sorted(p for p in depth_dir.iterdir() if p.suffix.lower() == ".png")
        if not depths:
            raise DatasetError(f"{depth_dir}: empty sequence (no .png depth images)")
        if len(images) != len(depths):
            raise DatasetError(f"{self.root}: {len(images)} colour images but {len(depths)} depth images")
        for a, b in zip(images, depths, strict=True):
            if a.stem != b.stem:
                raise DatasetError(f"{self.root}: colour {a.name} and depth {b.name} do not pair up by name")
        poses_path = self.root / "poses.txt"
        flat = read_matrix(poses_path, "poses.txt")
        if flat.shape[1] != 16:
            raise DatasetError(f"{poses_path}: each line must hold 16 numbers (a 4x4 matrix), got {flat.shape[1]}")
        if len(flat) != len(depths):
            raise DatasetError(f"{poses_path}: {len(flat)} poses for {len(depths)} frames")
        self._poses = [load_pose(row.reshape(4, 4), f"{poses_path}:{n + 1}") for n, row in enumerate(flat)]
        self._pairs = list(zip(images, depths, strict=True))

    def __len__(self) -> int:
        return len(self._pairs)

    def __getitem__(self, index: int) -> Frame:
        index = check_index(index, len(self))
        color_path, depth_path = self._pairs[index]
        depth = read_depth(depth_path, 1000.0)
        color = fit_to_depth(read_color(color_path), depth.shape, str(color_path))
        return Frame(index, color, depth, self.intrinsics, np.array(self._poses[index]), index / FPS)

    @staticmethod
    def detect(path: Path) -> bool:
        return path.is_dir() and (path / "poses.txt").is_file() and (path / "images").is_dir()
