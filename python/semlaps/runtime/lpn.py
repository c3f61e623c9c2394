"""Sequential LPN inference with onnxruntime (numpy only, no torch).

Each frame goes through the exported per-frame step once. Its cache entry (latent
priors at strides 4/8/16, or stride-4 logits for late fusion), depth and pose enter a
ring buffer of the last M key-frames; later frames re-project what the buffer holds.
A frame becomes a key-frame every `key_every` frames; the buffer is emptied when the
sequence jumps (a frame gap longer than `max_gap`, or a pose change between
consecutive frames beyond `max_jump_m` / `max_jump_deg`), since old views would then
not describe the scene in front of the camera.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from PIL import Image

from .. import _core
from ..datasets.base import Frame
from ..geometry import camera_motion, check_intrinsics, check_pose, scale_intrinsics
from ..tone import ToneMatch, ToneRange

ONNX_FORMAT = "semlaps-lpn-onnx"
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "lpn-small-rgbd-240x320.onnx"


class ModelError(ValueError):
    """A model file is missing, unreadable or not a semlaps LPN export."""


@dataclass(frozen=True)
class Prediction:
    """probs: (h, w, 21) float32 class probabilities at the network's output resolution
    (stride 4 of its input; the input size for exports from before); views: how many
    views (this one + priors) went into it; ms: the network's time for this frame;
    `labels`: see there."""

    probs: np.ndarray
    views: int
    ms: float
    # What `labels` comes from: the labels themselves, or (scores (C, h, w), (H, W)).
    _labels: np.ndarray | tuple[np.ndarray, tuple[int, int]] = field(repr=False, compare=False)

    @cached_property
    def labels(self) -> np.ndarray:
        """(H, W) uint8: the arg-max of the scores bilinearly upsampled to the input
        frame's resolution. Computed when first read (a few ms per frame), since mapping
        fuses only `probs` and needs them only to score them."""
        if isinstance(self._labels, np.ndarray):
            return self._labels
        scores, (h, w) = self._labels
        return _core.upsampled_labels(scores, h, w)


@dataclass
class _KeyFrame:
    index: int
    depth: np.ndarray  # (1, H, W) at model resolution
    pose: np.ndarray  # (4, 4) float32
    cache: list[np.ndarray]  # one (C, h, w) map per cached level


def available_providers(device: str = "cpu") -> list[str]:
    """CPU, or CUDA first when asked for and present."""
    have = ort.get_available_providers()
    if device == "cuda":
        if "CUDAExecutionProvider" not in have:
            raise ModelError("onnxruntime has no CUDA provider here (install onnxruntime-gpu)")
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def open_session(
    path: Path, device: str = "cpu", threads: int | None = None, profile_prefix: str | None = None
) -> ort.InferenceSession:
    """An onnxruntime session for the model at `path`, or ModelError saying why not; with
    `profile_prefix`, onnxruntime's profiler records every node of every run."""
    if not path.is_file():
        raise ModelError(f"{path}: model file not found")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # the splat warp's If nodes make ORT warn about shapes
    if threads is not None:
        options.intra_op_num_threads = threads
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    # ORT threads spin within a run (many small ops) but stop when it returns: spinning on
    # after it took the cores from the native stages (fusion, QPOS) that come next, and
    # no spinning at all slowed the LPN (benches/pipeline.py, 2 cores).
    options.add_session_config_entry("session.force_spinning_stop", "1")
    try:
        return ort.InferenceSession(str(path), options, providers=available_providers(device))
    except Exception as e:  # onnxruntime raises its own exception types for bad files
        raise ModelError(f"{path}: cannot load the model ({e})") from e


#: The parts of an LPN step that `LPNRuntime.part_times` tells apart, as in the paper's
#: timing table: the frame's own encoders (with SSMA, ASPP and the latent projections),
#: the re-projection of the prior views' features and their averaging, and the decoder.
LPN_PARTS = ("encoder", "reprojection", "decoder")
_ENCODER_MODULES = ("rgb", "depth", "stages", "ssma", "aspp", "latent")


def part_times(events: list[dict[str, Any]]) -> list[dict[str, float]]:
    """ms per part (`LPN_PARTS`) of each run in an onnxruntime profile of an LPN export.
    Nodes are told apart by the module path torch gives their names (/stages.0/...,
    /decoder/...). The graph's own operations (no module) are the re-projection and the
    averaging, but for those that run before the first encoder node (the input's
    normalisation) or after the last decoder node (the logits' upsampling). The decoder
    starts on the coarse level while finer levels are still being re-projected, so the
    order alone does not tell them apart."""
    runs = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e.get("name") == "model_run")
    nodes = sorted((e["ts"], e["dur"], e["name"]) for e in events if e.get("cat") == "Node")
    out = []
    k = 0
    for start, end in runs:
        while k < len(nodes) and nodes[k][0] < start:
            k += 1
        run = []
        while k < len(nodes) and nodes[k][0] <= end:
            run.append(nodes[k])
            k += 1
        module = [n[2].split("/")[1].split(".")[0] if n[2].count("/") > 1 else "" for n in run]
        first_encoder = min((i for i, m in enumerate(module) if m in _ENCODER_MODULES), default=len(run))
        last_decoder = max((i for i, m in enumerate(module) if m == "decoder"), default=len(run))
        ms = dict.fromkeys(LPN_PARTS, 0.0)
        for i, ((_, dur, _), m) in enumerate(zip(run, module, strict=True)):
            if m in _ENCODER_MODULES or (not m and i < first_encoder):
                part = "encoder"
            elif m == "decoder" or (not m and i > last_decoder):
                part = "decoder"
            else:
                part = "reprojection"
            ms[part] += dur / 1000.0
        out.append(ms)
    return out


def read_metadata(session: ort.InferenceSession, path: Path) -> dict[str, Any]:
    raw = session.get_modelmeta().custom_metadata_map.get("semlaps")
    if raw is None:
        raise ModelError(f"{path}: an ONNX file, but not a semlaps LPN export (no 'semlaps' metadata)")
    meta = json.loads(raw)
    if meta.get("format") != ONNX_FORMAT:
        raise ModelError(f"{path}: unknown model format {meta.get('format')!r}")
    if meta.get("scores", "probabilities") not in ("probabilities", "logits"):
        raise ModelError(f"{path}: unknown class scores {meta['scores']!r} (expected probabilities or logits)")
    if "tone_range" in meta:
        try:
            ToneRange.from_dict(meta["tone_range"])
        except ValueError as e:
            raise ModelError(f"{path}: {e}") from e
    return meta


class LPNRuntime:
    """Runs an exported LPN over a sequence, one frame at a time.

    views: views per prediction (the frame itself + up to views-1 prior key-frames);
    default 3 (LPN-M3, the paper's default), at most the model's slots + 1. A
    single-view model always uses 1. profile: record how long each part of every step
    takes (onnxruntime's profiler, which keeps every node's record until `part_times`).
    tone_match: bring the sequence's brightness and contrast into the range of the
    model's training images (`semlaps.tone`), for models whose export records it.
    """

    def __init__(
        self,
        model: str | Path | None = None,
        views: int | None = None,
        key_every: int = 20,
        max_gap: int = 80,
        max_jump_m: float = 0.5,
        max_jump_deg: float = 30.0,
        device: str = "cpu",
        threads: int | None = None,
        profile: bool = False,
        tone_match: bool = True,
    ):
        self.path = Path(model) if model is not None else DEFAULT_MODEL
        self._profile_dir = tempfile.mkdtemp(prefix="semlaps-lpn-profile-") if profile else None
        prefix = None if self._profile_dir is None else str(Path(self._profile_dir) / "lpn")
        self.session = open_session(self.path, device, threads, prefix)
        self._part_times: list[dict[str, float]] | None = None
        self.meta = read_metadata(self.session, self.path)
        self.size = (int(self.meta["height"]), int(self.meta["width"]))
        # What the first output holds: exports before logits had the probabilities.
        self.logits = self.meta.get("scores", "probabilities") == "logits"
        self.slots = int(self.meta["slots"])
        self.levels = self.meta["cache"]
        max_views = self.slots + 1
        if views is None:
            views = min(3, max_views)
        if not 1 <= views <= max_views:
            raise ValueError(f"{self.meta['name']} takes 1 to {max_views} views, got views={views}")
        if key_every < 1 or max_gap < 1:
            raise ValueError(f"key_every and max_gap must be positive, got {key_every}, {max_gap}")
        self.views, self.key_every, self.max_gap = views, key_every, max_gap
        self.max_jump_m, self.max_jump_deg = max_jump_m, max_jump_deg
        self.tone: ToneMatch | None = None
        if tone_match and "tone_range" in self.meta:
            self.tone = ToneMatch(ToneRange.from_dict(self.meta["tone_range"]))
        self.inputs = {i.name for i in self.session.get_inputs()}
        self.buffer: deque[_KeyFrame] = deque(maxlen=max(self.views - 1, 1))
        self._last: tuple[int, np.ndarray] | None = None
        self._count = 0
        self.resets = 0

    @property
    def name(self) -> str:
        return str(self.meta["name"])

    def part_times(self) -> list[dict[str, float]]:
        """With `profile`: ms per part (`LPN_PARTS`) of every step so far, in order. The
        first call ends the profiling (onnxruntime cannot resume it), so later steps are
        not recorded; later calls return the same list."""
        if self._profile_dir is None:
            raise ValueError("part_times needs an LPNRuntime made with profile=True")
        if self._part_times is None:
            path = Path(self.session.end_profiling())
            try:
                self._part_times = part_times(json.loads(path.read_text()))
            finally:
                shutil.rmtree(self._profile_dir, ignore_errors=True)
        return self._part_times

    def reset(self) -> None:
        self.buffer.clear()
        self._last = None

    def _prepare(self, color: np.ndarray, depth: np.ndarray, k: np.ndarray):
        h, w = depth.shape
        if color.shape != (h, w, 3):
            raise ValueError(f"colour {color.shape} and depth {depth.shape} must have the same size (H, W, 3) / (H, W)")
        mh, mw = self.size
        if (h, w) != (mh, mw):
            color = np.asarray(Image.fromarray(color).resize((mw, mh), Image.BILINEAR))
            depth = np.asarray(Image.fromarray(depth.astype(np.float32)).resize((mw, mh), Image.NEAREST))
            k = scale_intrinsics(k, mw / w, mh / h)
        if self.tone is not None:
            color = self.tone(color)
        rgb = (np.ascontiguousarray(color.transpose(2, 0, 1), dtype=np.float32) / 255.0)[None]
        # One-pixel gaps (a registration moiré on real sensors) filled as in training.
        d = _core.fill_thin_depth_holes(np.ascontiguousarray(depth, dtype=np.float32))[None, None]
        return rgb, d, k.astype(np.float32)[None]

    def _jumped(self, index: int, pose: np.ndarray) -> bool:
        if self._last is None:
            return False
        last_index, last_pose = self._last
        if index - last_index > self.max_gap or index < last_index:
            return True
        moved, turned = camera_motion(last_pose, pose)
        return moved > self.max_jump_m or turned > self.max_jump_deg

    def _feed(self, rgb, depth, k, pose) -> dict[str, np.ndarray]:
        mh, mw = self.size
        priors = list(self.buffer)[::-1][: self.views - 1]  # newest first
        m = max(len(priors), 1)  # the slot axis is dynamic; one empty slot when there is none
        prior_depth = np.zeros((1, m, 1, mh, mw), np.float32)
        prior_pose = np.tile(np.eye(4, dtype=np.float32), (1, m, 1, 1))
        valid = np.zeros((1, m), np.float32)
        maps = [np.zeros((1, m, lv["channels"], lv["height"], lv["width"]), np.float32) for lv in self.levels]
        for j, kf in enumerate(priors):
            prior_depth[0, j], prior_pose[0, j], valid[0, j] = kf.depth, kf.pose, 1.0
            for level, cached in zip(maps, kf.cache, strict=True):
                level[0, j] = cached
        feed = {"rgb": rgb, "depth": depth, "k": k, "pose": pose[None].astype(np.float32)}
        feed.update(prior_depth=prior_depth, prior_pose=prior_pose, prior_valid=valid)
        feed.update({f"prior_{lv['name']}": x for lv, x in zip(self.levels, maps, strict=True)})
        return {name: x for name, x in feed.items() if name in self.inputs}

    def step(
        self, color: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray, index: int | None = None
    ) -> Prediction:
        """Predicts one frame: colour (H, W, 3) uint8, depth (H, W) metres, the 3x3
        intrinsics of the depth image, the 4x4 camera-to-world pose, and the frame
        number (default: one more than the last)."""
        index = self._count if index is None else int(index)
        self._count = index + 1
        k = check_intrinsics(intrinsics, f"frame {index}")
        pose = check_pose(pose, f"frame {index}")
        if self._jumped(index, pose):
            self.reset()
            self.resets += 1
        rgb, d, k_model = self._prepare(np.asarray(color), np.asarray(depth), k)
        feed = self._feed(rgb, d, k_model, pose)
        start = time.perf_counter()
        outputs = self.session.run(None, feed)
        ms = 1000.0 * (time.perf_counter() - start)
        scores = outputs[0][0]
        probs, labels = _core.class_planes_to_pixels(scores, softmax=self.logits)
        used = 1 + min(len(self.buffer), self.views - 1)
        newest = self.buffer[-1].index if self.buffer else None
        if self.views > 1 and (newest is None or index - newest >= self.key_every):
            self.buffer.append(_KeyFrame(index, d[0], pose.astype(np.float32), [o[0] for o in outputs[1:]]))
        self._last = (index, pose)
        size = np.asarray(depth).shape
        return Prediction(probs, used, ms, labels if labels.shape == size else (scores, size))

    def __call__(self, frame: Frame) -> Prediction:
        return self.step(frame.color, frame.depth, frame.intrinsics, frame.pose, frame.index)
