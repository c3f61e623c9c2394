"""ScanNet's `.sens` sensor streams, read natively by the core (no python2 SensReader):
colour (JPEG) and depth (zlib uint16) per frame with the camera-to-world pose. Colour is
resized to the depth image (in the core), whose intrinsics the frames carry; frames whose pose is
invalid (-inf, where ScanNet's tracking failed) are skipped with a warning.

A raw scene folder (`scans/<scene>/` holding `<scene>.sens`) opens the same way, and the scene's label images
(`label-filt/` or `<scene>_2d-label-filt.zip`, raw ids mapped through the label map) give
the frames their labels. Read in order, frames are decoded a few at a time in parallel."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .. import _core
from ..classes import nyu40_to_scannet20
from .base import DatasetError, Frame, check_aspect, check_index, load_intrinsics, resize_labels
from .label_map import RawLabelFrames

# Frames decoded together (in parallel, in the core) once reading goes in order.
READ_AHEAD = 8


class SensDataset:
    layout = "sens"

    def __init__(self, path: str | Path, label_map: str | Path | None = None):
        self.path = Path(path)
        if self.path.is_dir():  # a raw scene folder
            self.path = self.path / f"{self.path.name}.sens"
        try:
            self.sens = _core.SensFile(self.path)
        except (ValueError, OSError) as e:
            raise DatasetError(str(e)) from e
        for w in self.sens.warnings:
            warnings.warn(w, stacklevel=2)
        self.name = self.path.stem
        self.root = self.path.parent
        self.header = self.sens.header
        self.intrinsics = load_intrinsics(self.header["intrinsic_depth"][:3, :3], f"{self.path} (depth intrinsics)")
        self.frames = [i for i in range(len(self.sens)) if np.isfinite(self.sens.pose(i)).all()]
        skipped = len(self.sens) - len(self.frames)
        if skipped:
            warnings.warn(f"{self.path}: skipped {skipped} frame(s) with invalid (inf/NaN) poses", stacklevel=2)
        if not self.frames:
            raise DatasetError(f"{self.path}: no frame with a valid pose")
        # Colour is resized onto depth in the core.
        (cw, ch), (dw, dh) = self.header["color_size"], self.header["depth_size"]
        check_aspect((cw, ch), (dw, dh), str(self.path))
        self.depth_size = (dw, dh)
        # Only a scene folder named like the stream holds the stream's labels.
        self.labels = RawLabelFrames.find(self.root, label_map) if self.root.name == self.name else None
        self._ahead: dict[int, dict] = {}
        self._last = -2

    def __len__(self) -> int:
        return len(self.frames)

    def _decoded(self, index: int) -> dict:
        if index not in self._ahead:
            # In order: decode the next few together; random access: just this one.
            stop = min(index + READ_AHEAD, len(self)) if index == self._last + 1 else index + 1
            batch = range(index, stop)
            try:
                frames = self.sens.frames([self.frames[j] for j in batch], color_size=self.depth_size)
                self._ahead = dict(zip(batch, frames, strict=True))
            except ValueError as e:
                raise DatasetError(str(e)) from e
        self._last = index
        return self._ahead.pop(index)

    def __getitem__(self, index: int) -> Frame:
        index = check_index(index, len(self))
        i = self.frames[index]
        f = self._decoded(index)
        labels = None
        if self.labels is not None:
            nyu40 = self.labels.nyu40(i)
            labels = None if nyu40 is None else nyu40_to_scannet20(resize_labels(nyu40, f["depth"].shape))
        return Frame(i, f["color"], f["depth"], self.intrinsics.copy(), f["pose"], f["timestamp_depth"] * 1e-6, labels)

    @staticmethod
    def detect(path: Path) -> bool:
        return (path.suffix == ".sens" and path.is_file()) or (path / f"{path.name}.sens").is_file()
