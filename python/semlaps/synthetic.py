"""Synthetic indoor RGB-D sequences with exact ground truth.

`SyntheticSequence` renders a procedural room (native renderer) along a walking camera
path, through a depth-sensor model, and behaves like any other dataset; `write_scannet`
stores it in ScanNet's export layout together with the ground-truth mesh.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from . import _core
from .classes import nyu40_to_scannet20
from .datasets.base import Frame, check_index

SENSORS = ("exact", "kinect", "d455")
ROOM_KINDS = ("living", "bedroom", "kitchen", "bathroom", "office")
JPEG_QUALITY = 95


def scannet_like_intrinsics(width: int, height: int) -> np.ndarray:
    """ScanNet's depth-camera intrinsics (640x480) scaled to `width` x `height`."""
    sx, sy = width / 640.0, height / 480.0
    return np.array([[577.87 * sx, 0.0, 320.0 * sx - 0.5], [0.0, 577.87 * sy, 240.0 * sy - 0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RenderedFrame:
    """Everything the generator knows about one frame."""

    index: int
    color: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, through the sensor model
    depth_exact: np.ndarray  # (H, W) float32 metres, no noise
    nyu40: np.ndarray  # (H, W) uint16
    instance: np.ndarray  # (H, W) uint16
    pose: np.ndarray  # (4, 4) camera-to-world


class SyntheticSequence:
    """A generated sequence; indexing returns `Frame`s with ScanNet-20 labels."""

    layout = "synthetic"

    def __init__(
        self,
        seed: int = 0,
        frames: int = 300,
        width: int = 640,
        height: int = 480,
        sensor: str = "exact",
        kind: str | None = None,
        ceiling: bool = True,
        fps: float = 30.0,
    ):
        if sensor not in SENSORS:
            raise ValueError(f"unknown depth sensor '{sensor}', expected one of: {', '.join(SENSORS)}")
        if frames < 1:
            raise ValueError(f"a sequence needs at least one frame, got frames={frames}")
        if not (8 <= width <= 8192 and 8 <= height <= 8192):
            raise ValueError(f"image size must be between 8 and 8192 pixels a side, got {width}x{height}")
        self.seed, self.sensor, self.fps = seed, sensor, fps
        self.width, self.height = width, height
        self.scene = _core.SyntheticScene(seed, kind, ceiling)
        self.poses = self.scene.trajectory(frames, fps)
        self.intrinsics = scannet_like_intrinsics(width, height)
        self.name = f"synthetic-{seed:04d}"

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, index: int) -> RenderedFrame:
        index = check_index(index, len(self))
        pose = self.poses[index]
        r = self.scene.render(pose, self.intrinsics, self.width, self.height)
        depth_mm = _core.apply_depth_noise(r["depth"], r["incidence"], self.sensor, self.seed, index)
        return RenderedFrame(index, r["color"], depth_mm, r["depth"], r["label"], r["instance"], pose.copy())

    def __getitem__(self, index: int) -> Frame:
        f = self.render(index)
        depth = f.depth_mm.astype(np.float32) / np.float32(1000.0)
        labels = nyu40_to_scannet20(f.nyu40)
        return Frame(f.index, f.color, depth, self.intrinsics.copy(), f.pose, f.index / self.fps, labels)

    def visible_vertices(self, vertices: np.ndarray, every: int = 1, tolerance: float = 0.005) -> np.ndarray:
        """Mask of the `vertices` that at least one of every `every`-th frame sees (exact
        depth within `tolerance` of the vertex's own). The ground-truth mesh also holds
        surfaces no camera can see (the wall behind a picture, the floor under a bed);
        scores over the seen vertices are what a scan of this walk can be judged on."""
        seen = np.zeros(len(vertices), bool)
        homo = np.hstack([np.asarray(vertices, np.float64), np.ones((len(vertices), 1))])
        k = self.intrinsics
        for i in range(0, len(self), every):
            pose = self.poses[i]
            depth = self.scene.render(pose, k, self.width, self.height)["depth"]
            cam = homo @ np.linalg.inv(pose)[:3].T
            z = cam[:, 2]
            front = z > 0.05
            zs = np.where(front, z, 1.0)
            u = np.rint(k[0, 0] * cam[:, 0] / zs + k[0, 2]).astype(np.int64)
            v = np.rint(k[1, 1] * cam[:, 1] / zs + k[1, 2]).astype(np.int64)
            inside = front & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
            d = np.zeros(len(vertices), np.float32)
            d[inside] = depth[v[inside], u[inside]]
            seen |= inside & (d > 0) & (np.abs(d - z) < tolerance)
        return seen

    def gt_mesh_name(self) -> str:
        return f"{self.name}_vh_clean_2.labels.ply"

    def write_scannet(self, out: str | Path, progress: Callable[[int], None] | None = None) -> Path:
        """Writes the sequence in ScanNet's export layout under `out` and returns it.
        `progress` is called with 1 after each frame."""
        out = Path(out)
        for sub in ("color", "depth", "pose", "intrinsic", "label-nyu40", "instance"):
            (out / sub).mkdir(parents=True, exist_ok=True)
        k4 = np.eye(4)
        k4[:3, :3] = self.intrinsics
        for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
            np.savetxt(out / "intrinsic" / name, k4, fmt="%.6f")
        for name in ("extrinsic_color.txt", "extrinsic_depth.txt"):
            np.savetxt(out / "intrinsic" / name, np.eye(4), fmt="%.6f")
        for i in range(len(self)):
            f = self.render(i)
            Image.fromarray(f.color).save(out / "color" / f"{i}.jpg", quality=JPEG_QUALITY)
            Image.fromarray(f.depth_mm).save(out / "depth" / f"{i}.png")
            np.savetxt(out / "pose" / f"{i}.txt", f.pose, fmt="%.9f")
            Image.fromarray(f.nyu40.astype(np.uint8)).save(out / "label-nyu40" / f"{i}.png")
            Image.fromarray(f.instance).save(out / "instance" / f"{i}.png")
            if progress is not None:
                progress(1)
        self.scene.write_gt_mesh(out / self.gt_mesh_name())
        meta = {
            "generator": "semlaps.synthetic",
            "seed": self.seed,
            "kind": self.scene.kind,
            "room_size_m": list(self.scene.size),
            "frames": len(self),
            "width": self.width,
            "height": self.height,
            "sensor": self.sensor,
            "fps": self.fps,
            "gt_mesh": self.gt_mesh_name(),
            "objects": [{"instance": i, "nyu40": c} for i, c in self.scene.objects()],
        }
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        return out


def expand_spec(spec: str) -> list[str]:
    """`synthetic:seed=3..5,frames=100` -> one spec per seed 3, 4, 5 (inclusive range);
    any other spec is returned as is."""
    if not spec.startswith("synthetic"):
        return [spec]
    head, _, rest = spec.partition(":")
    items = rest.split(",") if rest else []
    for j, item in enumerate(items):
        key, _, value = item.partition("=")
        if key == "seed" and ".." in value:
            lo, _, hi = value.partition("..")
            try:
                seeds = range(int(lo), int(hi) + 1)
            except ValueError as e:
                raise ValueError(f"synthetic spec: bad seed range {value!r} (expected e.g. 0..9)") from e
            if not seeds:
                raise ValueError(f"synthetic spec: empty seed range {value!r}")
            return [f"{head}:" + ",".join([*items[:j], f"seed={s}", *items[j + 1 :]]) for s in seeds]
    return [spec]


def parse_spec(spec: str) -> SyntheticSequence:
    """Builds a sequence from a spec such as `synthetic:seed=3,frames=100,sensor=kinect`."""
    if not spec.startswith("synthetic"):
        raise ValueError(f"not a synthetic spec: {spec!r}")
    rest = spec[len("synthetic") :].lstrip(":")
    kwargs: dict[str, object] = {}
    types = {"seed": int, "frames": int, "width": int, "height": int, "sensor": str, "kind": str, "fps": float}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key == "ceiling":
            kwargs[key] = value.lower() not in ("0", "false", "no")
        elif key in types:
            try:
                kwargs[key] = types[key](value)
            except ValueError as e:
                raise ValueError(f"synthetic spec: bad value for {key}: {value!r}") from e
        else:
            raise ValueError(f"synthetic spec: unknown key {key!r}; known: {', '.join([*types, 'ceiling'])}")
    return SyntheticSequence(**kwargs)  # type: ignore[arg-type]
