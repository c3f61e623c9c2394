"""MCAP logs (ROS 2 bags, since Iron their default storage) read natively by the core:
a `.mcap` file, or a rosbag2 folder holding one beside its `metadata.yaml`. Colour and
depth images (sensor_msgs/Image) are paired by time, intrinsics come from the camera
info, camera poses from /tf (+ /tf_static) or a pose topic. No ROS installation needed.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from .. import _core
from .base import DatasetError, Frame, check_index


def find_log(path: Path) -> Path:
    """The .mcap file at `path` (itself, or the one in a rosbag2 folder)."""
    if path.is_dir():
        logs = sorted(path.glob("*.mcap"))
        if not logs:
            raise DatasetError(f"{path}: no .mcap file in the folder")
        if len(logs) > 1:
            raise DatasetError(f"{path}: several .mcap files ({', '.join(p.name for p in logs)}): give one")
        return logs[0]
    return path


class McapDataset:
    """An MCAP log as a sequence of `Frame`s; see the module doc. Topic and frame names
    left as None are chosen automatically where that is unambiguous."""

    layout = "mcap"

    def __init__(
        self,
        path: str | Path,
        color_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        camera_frame: str | None = None,
    ):
        self.path = find_log(Path(path))
        try:
            self.log = _core.McapRgbd(self.path, color_topic, depth_topic, info_topic, pose_topic, world_frame,
                                      camera_frame)  # fmt: skip
        except (ValueError, OSError) as e:
            raise DatasetError(str(e)) from e
        for w in self.log.warnings:
            warnings.warn(w, stacklevel=2)
        self.name = self.path.stem
        self.intrinsics = self.log.intrinsics
        self.stamps = self.log.stamps

    def __len__(self) -> int:
        return len(self.log)

    def __getitem__(self, index: int) -> Frame:
        i = check_index(index, len(self))
        try:
            f = self.log.frame(i)
        except ValueError as e:
            raise DatasetError(str(e)) from e
        return Frame(i, f["color"], f["depth"], self.intrinsics.copy(), f["pose"], f["stamp"] * 1e-9)

    @staticmethod
    def detect(path: Path) -> bool:
        return path.suffix == ".mcap" or (path.is_dir() and (path / "metadata.yaml").is_file() and
                                          any(path.glob("*.mcap")))  # fmt: skip
