"""The mapping pipeline: one `Mapper` that takes frames one at a time, and `run` for a
whole sequence with its outputs on disk.

Per frame the depth (+ colour) is integrated into the voxel map. On key-frames (every
`key_every` frames, and sooner where the camera moved `key_move_m` or turned
`key_turn_deg` since the last one) the LPN labels the frame (sequentially, reusing its
cached prior views), the probabilities are fused into the map, and QPOS follows the map's changed
blocks incrementally, and SegConvNet refines the segments' labels, re-running only
what the changed segments affect. Every frame, key-frame or not, then gets a 2D label
image read from the map where its depth lands (SegConvNet's labels where refined, else
fusion's), so the frames between key-frames are labelled too, and consistently with
the map. Every stage is timed on every frame.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import signal
import threading
import time
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import _core
from .datasets.base import Dataset, Frame
from .geometry import axis_vector, camera_motion
from .mapping import oracle_labeller
from .meshes import write_mesh
from .segments import Z_UP, FloorTracker, MapSegments, TooFewSegments, map_segments

if typing.TYPE_CHECKING:
    from .runtime.lpn import Prediction

STAGES = ("integrate", "lpn", "fusion", "qpos", "segconv", "labels")
#: The LPN's parts, timed with `lpn_profile` (the paper's LPN timing table).
LPN_STAGES = ("lpn_encoder", "lpn_reprojection", "lpn_decoder")
#: What a key-frame's segment stages had to do, beside their times (0 on other frames):
#: the segments in the map after QPOS, those QPOS created, changed or removed, and those
#: whose labels SegConvNet re-ran (the changed ones and those a change reaches through its layers).
WORK = ("segments", "segments_changed", "segconv_rows")


@dataclass
class MapperConfig:
    """Every setting of a run; `config.yaml` in a run's folder holds the one it used."""

    voxel_size: float = 0.02
    truncation_voxels: float = 4.0
    min_depth: float = 0.1
    max_depth: float = 8.0
    key_every: int = 10  # frames between key-frames (LPN + fusion + QPOS), at most
    key_move_m: float = 0.3  # a key-frame sooner once the camera moved this far since the last (0: never)
    key_turn_deg: float = 20.0  # ... or turned this much (0: never)
    lpn_model: str | None = None  # default: the shipped demo model
    lpn_views: int = 3
    lpn_key_every: int = 20  # frames between the LPN's cached prior views
    lpn_profile: bool = False  # also time the LPN's encoder, re-projection and decoder (onnxruntime's profiler)
    lpn_tone_match: bool = True  # bring the colour's brightness and contrast into the LPN's training range
    device: str = "cpu"
    threads: int | None = None
    oracle_labels: bool = False  # fuse the dataset's own labels instead of the LPN's
    qpos: bool = True
    segment_size: float = 60.0
    segconv: bool = True  # refine segment labels with SegConvNet (needs qpos)
    segconv_model: str | None = None  # default: the shipped demo model
    segconv_every: int = 1  # key-frames between refinements (the outputs are always refined)
    mesh_min_weight: float = 2.0
    fusion_tolerance: float = 0.05
    frame_labels: bool = True  # every frame's label image from the map; off: key-frames', by the LPN

    @classmethod
    def load(cls, path: str | Path) -> MapperConfig:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: cannot read the config ({e})") from e
        if not isinstance(data, dict):
            raise ValueError(f"{path}: the config must be a mapping of settings")
        return cls().updated(data, str(path))

    def updated(self, values: dict[str, Any], where: str = "config") -> MapperConfig:
        """This config with `values` (by setting name) in place; an unknown name, or a value
        of the wrong type (`key_every: abc`, `qpos: nope`), is a ValueError naming it."""
        known = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"{where}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(known)}")
        types = typing.get_type_hints(type(self))
        return dataclasses.replace(self, **{name: _typed(where, name, v, types[name]) for name, v in values.items()})

    def dump(self, path: Path) -> None:
        path.write_text(yaml.safe_dump(dataclasses.asdict(self), sort_keys=False))


@dataclass
class FrameResult:
    """labels: (H, W) uint8, the map's labels seen from this frame (`Mapper.labels_in_view`),
    or with `frame_labels` off the LPN's on key-frames and None otherwise; `lpn_labels`:
    see there."""

    index: int
    key_frame: bool
    labels: np.ndarray | None
    ms: dict[str, float] = field(default_factory=dict)
    work: dict[str, int] = field(default_factory=dict)  # see `WORK`
    # The key-frame's labeller output: the LPN's prediction (its probabilities and scores
    # too, about 0.8 MB at 320x240: keep results only as long as needed), or the oracle's labels.
    labeller: Prediction | np.ndarray | None = field(default=None, repr=False)

    @property
    def lpn_labels(self) -> np.ndarray | None:
        """On key-frames, the LPN's own (or the oracle's) labels; the LPN's are computed
        when first read."""
        if self.labeller is None or isinstance(self.labeller, np.ndarray):
            return self.labeller
        return self.labeller.labels


class Mapper:
    """Builds the semantic map frame by frame; see the module doc."""

    def __init__(self, config: MapperConfig | None = None):
        self.config = cfg = config or MapperConfig()
        if cfg.key_every < 1:
            raise ValueError(f"key_every must be at least 1, got {cfg.key_every}")
        for name in ("key_move_m", "key_turn_deg"):
            value = getattr(cfg, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number of at least 0 (0: never), got {value!r}")
        self.map = _core.VoxelMap(
            voxel_size=cfg.voxel_size,
            truncation_voxels=cfg.truncation_voxels,
            min_depth=cfg.min_depth,
            max_depth=cfg.max_depth,
        )
        self.segments = _core.IncrementalQpos(expected_size=cfg.segment_size) if cfg.qpos else None
        self.runtime = None
        if not cfg.oracle_labels:
            from .runtime import LPNRuntime

            self.runtime = LPNRuntime(
                cfg.lpn_model,
                views=cfg.lpn_views,
                key_every=cfg.lpn_key_every,
                device=cfg.device,
                threads=cfg.threads,
                profile=cfg.lpn_profile,
                tone_match=cfg.lpn_tone_match,
            )
        self.refiner = None
        if cfg.segconv and cfg.qpos:
            from .runtime.segconv import IncrementalSegConv, SegConvRuntime

            self.refiner = IncrementalSegConv(SegConvRuntime(cfg.segconv_model, cfg.device, cfg.threads))
        self.refined: Refined | None = None
        self.timings: list[dict[str, float]] = []
        self._lpn_rows: list[dict[str, float]] = []  # the timing rows of the frames the LPN ran on
        self._lpn_parts_added = False
        self._frames = 0
        self._key_frames = 0
        self._last_key: tuple[int, np.ndarray] | None = None  # the last key-frame: its place in the sequence, its pose
        self._qpos_revision = 0
        self._refined_revision = -1
        self._segment_classes: np.ndarray | None = None  # uint8 by segment id: SegConvNet's classes
        self._camera_up = np.zeros(3)  # sum of the cameras' up directions (-y in OpenCV axes)
        self._floor = FloorTracker()  # the floor height of SegConvNet's gravity inputs

    def step(self, frame: Frame) -> FrameResult:
        cfg = self.config
        ms = dict.fromkeys(STAGES, 0.0)
        work = dict.fromkeys(WORK, 0)
        t = start = time.perf_counter()
        integrated = self.map.integrate(frame.depth, frame.intrinsics, frame.pose, frame.color)
        pose = np.asarray(frame.pose, np.float64)  # a valid pose: integrate checked it
        self._camera_up -= pose[:3, 1]
        ms["integrate"] = _since(t)
        key = self._is_key_frame(pose)
        if key:
            self._last_key = (self._frames, pose)
        self._frames += 1
        labeller: Prediction | np.ndarray | None = None
        if key:
            t = time.perf_counter()
            if self.runtime is not None:
                labeller = self.runtime(frame)
                probs = labeller.probs
            else:
                probs = oracle_labeller(frame)
                labeller = frame.labels
            ms["lpn"] = _since(t)
            fusion = (probs, frame.depth, frame.intrinsics, frame.pose, cfg.fusion_tolerance)
            if self.segments is not None:
                # The segments read only geometry: they update while the labels fuse.
                changes, fused = self.segments.update_map_and_fuse(
                    self.map, self._qpos_revision, *fusion, blocks=integrated["blocks"], min_weight=cfg.mesh_min_weight
                )
                self._qpos_revision = self.map.revision
                ms["fusion"], ms["qpos"] = fused["ms"], changes["ms"]
                work["segments"] = self.segments.segment_count
                work["segments_changed"] = sum(len(changes[k]) for k in ("created", "changed", "removed"))
            else:
                t = time.perf_counter()
                self.map.fuse(*fusion, blocks=integrated["blocks"])
                ms["fusion"] = _since(t)
            if self.refiner is not None and self._key_frames % cfg.segconv_every == 0:
                t = time.perf_counter()
                last = self.refiner.last
                self.refine()
                ms["segconv"] = _since(t)
                if self.refiner.last is not last:  # it ran (not: too few segments yet)
                    work["segconv_rows"] = self.refiner.last.recomputed
            self._key_frames += 1
        result = FrameResult(frame.index, key, None, ms, work, labeller)
        if cfg.frame_labels:
            t = time.perf_counter()
            result.labels = self.labels_in_view(frame.depth, frame.intrinsics, frame.pose)
            ms["labels"] = _since(t)
        else:
            result.labels = result.lpn_labels
        # The frame's time: less than the sum of the stages, of which fusion and QPOS overlap.
        ms["total"] = _since(start)
        self.timings.append({"frame": float(frame.index), "key_frame": float(key), **ms, **work})
        if key and self.runtime is not None:
            self._lpn_rows.append(self.timings[-1])
        return result

    def _is_key_frame(self, pose: np.ndarray) -> bool:
        """The first frame, `key_every` frames after the last key-frame, or sooner where the
        camera moved or turned enough since it: a fast camera leaves no stretch of the map
        unlabelled for long, and the LPN keeps its prior views (it drops them after jumps)."""
        cfg = self.config
        if self._last_key is None:
            return True
        frames, last = self._last_key
        if self._frames - frames >= cfg.key_every:
            return True
        moved, turned = camera_motion(last, pose)
        return (cfg.key_move_m > 0 and moved >= cfg.key_move_m) or (cfg.key_turn_deg > 0 and turned >= cfg.key_turn_deg)

    def labels_in_view(self, depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """The map's labels seen from a camera (any pose, e.g. a frame between key-frames):
        (H, W) uint8 for depth (H, W) metres, the 3x3 intrinsics and the camera-to-world
        pose. Each pixel takes the class the map holds where its depth lands: its
        segment's SegConvNet class as of the last refinement, else the fused class of the
        voxel there, else 0 (not yet labelled, or no valid depth). One-pixel gaps in the
        depth (a registration moiré on real sensors) are filled first, as for the LPN."""
        args = (
            _core.fill_thin_depth_holes(np.ascontiguousarray(depth, np.float32)),
            np.asarray(intrinsics, np.float64),
            np.asarray(pose, np.float64),
        )
        if self._segment_classes is None or self.segments is None:
            return self.map.labels_in_view(*args)
        return self.map.labels_in_view(*args, segments=self.segments, segment_classes=self._segment_classes)

    def refine(self) -> Refined | None:
        """SegConvNet's labels for the current segments (incrementally; nothing to do
        when the map has not changed since the last call). None while the map has
        fewer segments than the model's K."""
        if self.refiner is None or self.segments is None:
            return None
        if self._refined_revision == self.map.revision:
            return self.refined
        try:
            seg = map_segments(self.map, self.segments, self.refiner.runtime.k, self.up, self._floor)
        except TooFewSegments:
            return None
        probs = self.refiner.update(seg.ids, seg.inputs)
        labels = probs.argmax(axis=1).astype(np.uint8)
        self.refined = Refined(labels, seg)
        self._segment_classes = np.zeros(int(seg.ids.max()) + 1, np.uint8)
        self._segment_classes[seg.ids] = labels
        self._refined_revision = self.map.revision
        return self.refined

    def mesh(self) -> dict[str, np.ndarray]:
        """The map's mesh; its labels are SegConvNet's where the map has been refined,
        else Bayesian fusion's."""
        mesh = self.map.mesh(min_weight=self.config.mesh_min_weight)
        refined = self.refine()
        if refined is not None and len(mesh["vertices"]):
            mesh["fused_labels"] = mesh["labels"]
            mesh["labels"] = refined.labels_at(
                mesh["vertices"], radius=1.5 * self.config.voxel_size, fallback=mesh["labels"]
            )
        return mesh

    @property
    def up(self) -> tuple[float, float, float]:
        """The world's unit up direction: along `vertical_axis`, z before any frame."""
        axis = self.vertical_axis
        return Z_UP if axis is None else axis_vector(axis)

    @property
    def vertical_axis(self) -> str | None:
        """The world axis nearest the cameras' mean up direction ('z', '-y', ...): the
        vertical of a sequence whose poses come from a gravity-aware tracker, as a
        hand-held or head-worn camera is held level on average. None before any frame."""
        if not np.any(self._camera_up):
            return None
        axis = int(np.argmax(np.abs(self._camera_up)))
        return ("" if self._camera_up[axis] > 0 else "-") + "xyz"[axis]

    def finish_timing(self) -> None:
        """With `lpn_profile`: adds the LPN's parts (`LPN_STAGES`) to the timing rows. This
        ends the profiling, so frames mapped after it have none; it is done when the outputs
        are written and for `timing_summary`."""
        if not self.config.lpn_profile or self.runtime is None or self._lpn_parts_added or not self.timings:
            return
        self._lpn_parts_added = True
        profiled = self.runtime.part_times()
        if len(profiled) != len(self._lpn_rows):
            return  # a step failed after the LPN ran: which part is whose is not known
        for row in self.timings:
            row.update(dict.fromkeys(LPN_STAGES, 0.0))
        for row, parts in zip(self._lpn_rows, profiled, strict=True):
            row.update({f"lpn_{name}": ms for name, ms in parts.items()})

    def timing_summary(self) -> dict[str, dict[str, float]]:
        """Median and 90th percentile ms per stage, over all frames and over key-frames."""
        self.finish_timing()
        out = {}
        for subset, rows in (("all", self.timings), ("key", [r for r in self.timings if r["key_frame"]])):
            for stage in (*STAGES, *LPN_STAGES, "total"):
                values = [r[stage] for r in rows if stage in r]
                if values:
                    out[f"{subset}:{stage}"] = {
                        "median_ms": float(np.median(values)),
                        "p90_ms": float(np.percentile(values, 90)),
                    }
        return out

    def work_summary(self) -> dict[str, float]:
        """The median over key-frames of each count in `WORK`."""
        rows = [r for r in self.timings if r["key_frame"]]
        return {name: float(np.median([r[name] for r in rows])) for name in WORK} if rows else {}


class Refined:
    """SegConvNet's labels of the map's segments; the surface voxels they cover are
    `segments`' (read when first asked for, see `MapSegments`)."""

    def __init__(self, segment_labels: np.ndarray, segments: MapSegments):
        self.segment_labels = segment_labels  # (S,) uint8 class per segment
        self.segments = segments

    @property
    def ids(self) -> np.ndarray:
        """(S,) segment ids."""
        return self.segments.ids

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) float32 centres of the segmented voxels."""
        return self.segments.centers

    @property
    def voxel_labels(self) -> np.ndarray:
        """(N,) each segmented voxel's class, its segment's."""
        return self.segment_labels[self.segments.voxel_segment]

    def labels_at(self, points: np.ndarray, radius: float, fallback: np.ndarray | None = None) -> np.ndarray:
        """The label of the nearest refined voxel within `radius` of each point
        (`fallback`, or 0, where there is none)."""
        return labels_at(self.centers, self.voxel_labels, points, radius, fallback)


def labels_at(
    centers: np.ndarray, labels: np.ndarray, points: np.ndarray, radius: float, fallback: np.ndarray | None = None
) -> np.ndarray:
    """Labels moved from voxel centres to points by the nearest centre within `radius`."""
    nearest, _ = _core.nearest_points(
        np.ascontiguousarray(centers, np.float32), np.ascontiguousarray(points, np.float32), radius
    )
    out = np.zeros(len(points), labels.dtype) if fallback is None else np.asarray(fallback).astype(labels.dtype)
    found = nearest >= 0
    out[found] = labels[nearest[found]]
    return out


def _typed(where: str, name: str, value: Any, hint: Any) -> Any:
    """`value` as setting `name` of type `hint` takes it (bool, int, float, str, or one of
    them or None), or a ValueError saying what it must be. A whole number is a float too,
    but neither takes a bool."""
    kinds = [k for k in typing.get_args(hint) if k is not type(None)] or [hint]
    if value is None and type(None) in typing.get_args(hint):
        return None
    kind = kinds[0]
    if kind is bool and isinstance(value, bool):
        return value
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if kind is str and isinstance(value, str):
        return value
    words = {bool: "true or false", int: "a whole number", float: "a number", str: "a text"}
    also = " (or null)" if type(None) in typing.get_args(hint) else ""
    raise ValueError(f"{where}: {name} must be {words.get(kind, kind)}{also}, got {value!r}")


def _since(t: float) -> float:
    return 1000.0 * (time.perf_counter() - t)


def new_run_dir(out: Path) -> Path:
    """OUT/<timestamp>/ and an OUT/latest link to it."""
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    run, n = out / stamp, 1
    while run.exists():
        run, n = out / f"{stamp}-{n}", n + 1
    run.mkdir()
    latest = out / "latest"
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    os.symlink(run.name, latest)
    return run


def write_outputs(mapper: Mapper, run: Path, complete: bool) -> dict[str, Any]:
    """The map, meshes, segments, timing table and summary of a run (also after Ctrl-C)."""
    mesh = mapper.mesh()
    write_mesh(run / "mesh.ply", mesh, color_by="label")
    write_mesh(run / "mesh_rgb.ply", mesh, color_by="rgb")
    mapper.map.save(run / "map.semlaps")
    if mapper.segments is not None:
        voxels, seg = mapper.segments.assignments()
        extra = {}
        if mapper.refined is not None:
            r = mapper.refined
            extra = {"refined_centers": r.centers, "refined_labels": r.voxel_labels,
                     "segment_ids": r.ids, "segment_labels": r.segment_labels}  # fmt: skip
        np.savez_compressed(run / "segments.npz", voxels=voxels, segments=seg, **extra)
    mapper.finish_timing()
    if mapper.timings:
        with open(run / "timing.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(mapper.timings[0]))
            writer.writeheader()
            writer.writerows(mapper.timings)
    summary = {
        "complete": complete,
        "frames": len(mapper.timings),
        "key_frames": int(sum(r["key_frame"] for r in mapper.timings)),
        "blocks": mapper.map.block_count,
        "triangles": len(mesh["faces"]),
        "segments": mapper.segments.segment_count if mapper.segments is not None else None,
        "labeller": "oracle" if mapper.runtime is None else mapper.runtime.name,
        "refined": mapper.refined is not None,
        "up": mapper.vertical_axis,
        "timing": mapper.timing_summary(),
        "work": mapper.work_summary(),
    }
    (run / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def read_vertical_axis(run: Path) -> str | None:
    """The vertical a run found from its camera poses (summary.json's 'up'), if it has one."""
    try:
        up = json.loads((run / "summary.json").read_text()).get("up")
    except (OSError, ValueError, AttributeError):
        return None
    return up if isinstance(up, str) else None


@contextlib.contextmanager
def _stop_on_interrupt() -> Iterator[threading.Event]:
    """While active, the first Ctrl-C only sets the event, so the loop can finish its
    frame and write the outputs (an exception in the middle of a progress-bar update can
    leave its lock held); a second Ctrl-C interrupts at once."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def first(signum, frame):
        stop.set()
        signal.signal(signal.SIGINT, previous)

    previous = signal.signal(signal.SIGINT, first)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def run(
    dataset: Dataset,
    mapper: Mapper | MapperConfig,
    out: Path,
    frames: int | None = None,
    save_labels: bool = False,
    progress: Callable[[int], None] | None = None,
    on_frame: Callable[[Frame, FrameResult], None] | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Maps `dataset` (its first `frames` frames) into a new run folder under `out`,
    calling `on_frame(frame, result)` after each frame. On Ctrl-C the current frame is
    finished and the outputs so far are written before KeyboardInterrupt is raised."""
    if isinstance(mapper, MapperConfig):
        mapper = Mapper(mapper)
    folder = new_run_dir(out)
    mapper.config.dump(folder / "config.yaml")
    if save_labels:
        (folder / "labels").mkdir()
    count = len(dataset) if frames is None else min(frames, len(dataset))
    with _stop_on_interrupt() as stop:
        try:
            _map_frames(dataset, mapper, folder, count, save_labels, progress, on_frame, stop)
        except Exception:
            # A bad frame midway (unreadable file, broken pose) keeps what was mapped.
            if mapper.timings:
                write_outputs(mapper, folder, complete=False)
            raise
    if stop.is_set():
        write_outputs(mapper, folder, complete=False)
        raise KeyboardInterrupt
    return folder, write_outputs(mapper, folder, complete=True)


def _map_frames(
    dataset: Dataset,
    mapper: Mapper,
    folder: Path,
    count: int,
    save_labels: bool,
    progress: Callable[[int], None] | None,
    on_frame: Callable[[Frame, FrameResult], None] | None,
    stop: threading.Event,
) -> None:
    for i in range(count):
        f = dataset[i]
        result = mapper.step(f)
        if save_labels and result.labels is not None:
            from PIL import Image

            Image.fromarray(result.labels).save(folder / "labels" / f"{f.index:06d}.png")
        if on_frame is not None:
            on_frame(f, result)
        if progress is not None:
            progress(1)
        if stop.is_set():
            break
