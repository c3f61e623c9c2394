"""TUM RGB-D layout: `rgb.txt`, `depth.txt` and `groundtruth.txt` (timestamp tx ty tz qx
qy qz qw, the colour camera's optical centre in the world), depth PNGs at 5000 units per
metre. Each depth image is matched to the colour image and pose nearest in time, within
a tolerance. Intrinsics come from a `K.txt` beside the lists if there is one, else from
the Freiburg camera named in the folder, else the ROS default.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..geometry import quaternion_to_matrix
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

DEPTH_FACTOR = 5000.0
# Published calibrations of the Freiburg sensors (fx, fy, cx, cy); "default" is ROS's.
CAMERAS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def _read_list(path: Path, columns: int) -> list[list[str]]:
    require(path, "TUM list file")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < columns:
            raise DatasetError(f"{path}:{n}: expected {columns} columns, got {len(parts)}: {line!r}")
        rows.append(parts)
    return rows


def _nearest(times: np.ndarray, t: float) -> tuple[int, float]:
    j = int(np.searchsorted(times, t))
    best, gap = -1, np.inf
    for k in (j - 1, j):
        if 0 <= k < len(times) and abs(times[k] - t) < gap:
            best, gap = k, abs(times[k] - t)
    return best, gap


class TUMDataset:
    """Reader of the TUM RGB-D benchmark layout."""

    layout = "tum"

    def __init__(self, root: str | Path, tolerance: float = 0.02):
        self.root = Path(root)
        self.name = self.root.name
        rgb = _read_list(self.root / "rgb.txt", 2)
        depth = _read_list(self.root / "depth.txt", 2)
        gt = _read_list(self.root / "groundtruth.txt", 8)
        try:
            rgb_t = np.array([float(r[0]) for r in rgb])
            gt_t = np.array([float(r[0]) for r in gt])
            gt_v = np.array([[float(x) for x in r[1:8]] for r in gt])
            depth_t = [float(r[0]) for r in depth]
        except ValueError as e:
            raise DatasetError(f"{self.root}: non-numeric timestamp or pose value ({e})") from e
        if len(rgb_t) == 0 or len(depth_t) == 0 or len(gt_t) == 0:
            raise DatasetError(f"{self.root}: empty sequence (rgb.txt, depth.txt or groundtruth.txt lists nothing)")
        for name, t in (("rgb.txt", rgb_t), ("groundtruth.txt", gt_t)):
            if np.any(np.diff(t) < 0):
                raise DatasetError(f"{self.root / name}: timestamps are not sorted")
        self.intrinsics = self._intrinsics()
        self._frames: list[tuple[float, Path, Path, np.ndarray]] = []
        unmatched = 0
        for t, row in zip(depth_t, depth, strict=True):
            ci, cgap = _nearest(rgb_t, t)
            pi, pgap = _nearest(gt_t, t)
            if cgap > tolerance or pgap > tolerance:
                unmatched += 1
                continue
            v = gt_v[pi]
            m = np.eye(4)
            try:
                m[:3, :3] = quaternion_to_matrix(*v[3:7])
            except ValueError as e:
                raise DatasetError(f"{self.root / 'groundtruth.txt'}: pose at t={gt_t[pi]}: {e}") from e
            m[:3, 3] = v[:3]
            pose = load_pose(m, f"{self.root / 'groundtruth.txt'} at t={gt_t[pi]}")
            self._frames.append((t, self.root / rgb[ci][1], self.root / row[1], pose))
        if not self._frames:
            raise DatasetError(f"{self.root}: no depth image has a colour image and a pose within {tolerance} s")
        if unmatched:
            warnings.warn(
                f"{self.root}: {unmatched} depth image(s) had no colour image or pose within "
                f"{tolerance} s and were skipped",
                stacklevel=2,
            )

    def _intrinsics(self) -> np.ndarray:
        k_path = self.root / "K.txt"
        if k_path.is_file():
            return load_intrinsics(read_matrix(k_path, "intrinsics"), str(k_path))
        name = self.root.name.lower()
        fx, fy, cx, cy = next((v for k, v in CAMERAS.items() if k in name), CAMERAS["default"])
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, index: int) -> Frame:
        index = check_index(index, len(self))
        t, color_path, depth_path, pose = self._frames[index]
        depth = read_depth(depth_path, DEPTH_FACTOR)
        color = fit_to_depth(read_color(color_path), depth.shape, str(color_path))
        return Frame(index, color, depth, self.intrinsics, pose, t)

    @staticmethod
    def detect(path: Path) -> bool:
        return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()
