"""ScanNet's `.sens` sensor streams, read natively by the core (no python2 SensReader):
colour (JPEG) and depth (zlib uint16) per frame with the camera-to-world pose. Colour is
resized to the depth image, whose intrinsics the frames carry; frames whose pose is
invalid (-inf, where ScanNet's tracking failed) are skipped with a warning."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .. import _core
from .base import DatasetError, Frame, check_index, fit_to_depth, load_intrinsics


class SensDataset:
    layout = "sens"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.sens = _core.SensFile(self.path)
        except (ValueError, OSError) as e:
            raise DatasetError(str(e)) from e
        for w in self.sens.warnings:
            warnings.warn(w, stacklevel=2)
        self.name = self.path.stem
        self.header = self.sens.header
        self.intrinsics = load_intrinsics(self.header["intrinsic_depth"][:3, :3], f"{self.path} (depth intrinsics)")
        self.frames = [i for i in range(len(self.sens)) if np.isfinite(self.sens.pose(i)).all()]
        skipped = len(self.sens) - len(self.frames)
        if skipped:
            warnings.warn(f"{self.path}: skipped {skipped} frame(s) with invalid (inf/NaN) poses", stacklevel=2)
        if not self.frames:
            raise DatasetError(f"{self.path}: no frame with a valid pose")

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Frame:
        i = self.frames[check_index(index, len(self))]
        try:
            f = self.sens.frame(i)
        except ValueError as e:
            raise DatasetError(str(e)) from e
        color = fit_to_depth(f["color"], f["depth"].shape, f"{self.path} frame {i}")
        return Frame(i, color, f["depth"], self.intrinsics.copy(), f["pose"], f["timestamp_depth"] * 1e-6)

    @staticmethod
    def detect(path: Path) -> bool:
        return path.suffix == ".sens" and path.is_file()
