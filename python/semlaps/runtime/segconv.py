"""SegConvNet inference with onnxruntime (numpy only, no torch): full runs, and exact
incremental runs that recompute only what depends on the segments that changed."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import _core
from ..segments import HEIGHT, UP_NORMAL, WORLD
from .lpn import ModelError, open_session

ONNX_FORMAT = "semlaps-segconv-onnx/2"
# A segment map as SegConvNet takes it (see `semlaps.segments.segconv_inputs`).
GEOMETRY_NAMES = ("features", "centres", "normals", "covariances", "neighbours")
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "segconv-k32.onnx"


def softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


class SegConvRuntime:
    """Class probabilities (S, 21) of segments from their SegConvNet inputs
    (`semlaps.segments.segconv_inputs`). The graph is the network's update step
    (`SegConvNet.update`); `__call__` runs it on every segment."""

    def __init__(self, model: str | Path | None = None, device: str = "cpu", threads: int | None = None):
        self.path = Path(model) if model is not None else DEFAULT_MODEL
        self.session = open_session(self.path, device=device, threads=threads)
        raw = self.session.get_modelmeta().custom_metadata_map.get("semlaps")
        meta = json.loads(raw) if raw else {}
        if meta.get("format") != ONNX_FORMAT or "layers" not in meta:
            raise ModelError(f"{self.path}: not a semlaps SegConvNet export (or one from an older version)")
        self.k = int(meta["k"])
        self.layers = int(meta["layers"])
        self.channels = int(meta["channels"])
        self.in_features = int(meta["config"]["in_features"])
        self.config = meta["config"]
        # The columns within in_features that the network does not read. Exports from
        # before the gravity inputs lack that key: they read no gravity columns.
        gravity = self.config.get("gravity_inputs", False)
        groups = (
            (WORLD, self.config.get("geometric_inputs", True)),
            (HEIGHT, gravity and self.config.get("height_input", True)),
            (UP_NORMAL, gravity),
        )
        self.unread = np.array(
            [c for group, read in groups if not read for c in range(group.start, min(group.stop, self.in_features))],
            np.int64,
        )

    def check(self, inputs: dict[str, np.ndarray]) -> None:
        f, nb = inputs["features"], inputs["neighbours"]
        s = len(f)
        if s == 0:
            raise ValueError("no segments (an empty map?)")
        if f.ndim != 2 or f.shape[1] < self.in_features:
            raise ValueError(f"expected features of shape (S, {self.in_features}) or wider, got {f.shape}")
        if nb.shape != (s, self.k):
            raise ValueError(f"this model takes K = {self.k} neighbours per segment, got shape {nb.shape}")
        if nb.min() < 0 or nb.max() >= s:
            raise ValueError("neighbour indices must lie in 0..S-1")
        if not np.isfinite(inputs["covariances"]).all():
            raise ValueError("segment covariances must be finite")

    def step(
        self, inputs: dict[str, np.ndarray], rows: list[np.ndarray], caches: list[np.ndarray]
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """One run of the graph: logits of rows[-1] and the updated per-layer caches."""
        self.check(inputs)
        x = {name: np.ascontiguousarray(inputs[name], np.int64 if name == "neighbours" else np.float32)
             for name in GEOMETRY_NAMES}  # fmt: skip
        # The model takes the first in_features columns (older models fewer than there are).
        x["features"] = np.ascontiguousarray(x["features"][:, : self.in_features])
        # The weight-net's inputs, natively: as tensor operations they were most of the graph's time.
        kernel_in = _core.segconv_kernel_inputs(
            x["centres"], x["normals"], x["covariances"], x["neighbours"], np.ascontiguousarray(rows[-1], np.int64),
            self.config["view_invariant"], self.config["directional_variances"],
        )  # fmt: skip
        feed = {"features": x["features"], "kernel_inputs": kernel_in, "neighbours": x["neighbours"]}
        feed.update({f"rows{i}": np.ascontiguousarray(r, np.int64) for i, r in enumerate(rows)})
        # Where each layer's rows sit within the last layer's (all ascending).
        feed.update({f"at{i}": np.searchsorted(rows[-1], r).astype(np.int64) for i, r in enumerate(rows[1:])})
        feed.update({f"cache{i}": np.ascontiguousarray(c, np.float32) for i, c in enumerate(caches)})
        logits, *values = self.session.run(None, feed)
        return logits, values

    def __call__(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        s = len(inputs["features"])
        every = np.arange(s, dtype=np.int64)
        empty = np.zeros((s, self.channels), np.float32)
        logits, _ = self.step(inputs, [every] * (self.layers + 1), [empty] * self.layers)
        return softmax(logits)


@dataclass
class UpdateStats:
    segments: int
    changed: int  # segments with new input features or geometry, or new neighbours
    recomputed: int  # segments whose last layer was re-run


class IncrementalSegConv:
    """SegConvNet kept up to date with a changing segment map, exactly.

    `update(ids, inputs)` takes the current segments (stable ids, e.g. from
    `_core.IncrementalQpos`, and their inputs) and returns every segment's probabilities,
    as a full run would, while re-running each layer only where its output can differ:
    a segment's layer-l output depends on its own and its K neighbours' geometry, its
    neighbour list, and its neighbours' layer-(l-1) outputs."""

    def __init__(self, runtime: SegConvRuntime):
        self.runtime = runtime
        # The last run's inputs (ids and GEOMETRY_NAMES): none yet.
        self.inputs: dict[str, np.ndarray] = {
            "ids": np.zeros(0, np.int64),
            "features": np.zeros((0, runtime.in_features), np.float32),
            "centres": np.zeros((0, 3), np.float32),
            "normals": np.zeros((0, 3), np.float32),
            "covariances": np.zeros((0, 3, 3), np.float32),
            "neighbours": np.zeros((0, runtime.k), np.int64),
        }
        self.caches: list[np.ndarray] = []
        self.logits = np.zeros((0, 0), np.float32)
        self.last = UpdateStats(0, 0, 0)

    def update(self, ids: np.ndarray, inputs: dict[str, np.ndarray]) -> np.ndarray:
        rt = self.runtime
        rt.check(inputs)
        ids = np.asarray(ids, np.int64)
        s = len(ids)
        if ids.shape != (s,) or s != len(inputs["features"]):
            raise ValueError("ids must be one id per segment")
        # The inputs as the network takes them, copied: they are the next update's "before".
        now = {name: np.array(inputs[name], np.int64 if name == "neighbours" else np.float32, order="C")
               for name in GEOMETRY_NAMES}  # fmt: skip
        # Only the columns the model reads: a change elsewhere (say, a segment's colour for a
        # model of probabilities) re-runs nothing.
        now["features"] = np.ascontiguousarray(now["features"][:, : rt.in_features])
        now["features"][:, rt.unread] = 0.0
        now["ids"] = np.array(ids, order="C")
        # Each segment's row in the last run (-1: new) and the rows each layer re-runs,
        # natively: as numpy passes it was a millisecond per key-frame. Repeated ids raise.
        old, rows, changed = _core.segconv_rerun(self.inputs, now, rt.layers)
        kept = np.flatnonzero(old >= 0)

        # Last run's values and logits by row, one gather each: a new segment's row holds
        # another's, but a new segment's features count as changed, so every layer
        # recomputes it.
        if kept.size:
            source = np.maximum(old, 0)
            caches = [c[source] for c in self.caches]
            logits = self.logits[source]
        else:
            caches = [np.zeros((s, rt.channels), np.float32) for _ in range(rt.layers)]
            logits = np.zeros((s, rt.config["num_classes"]), np.float32)
        if rows[-1].size:
            new_logits, caches = rt.step(now, rows, caches)
            logits[rows[-1]] = new_logits
        self.inputs, self.caches, self.logits = now, caches, logits
        self.last = UpdateStats(s, changed, len(rows[-1]))
        return softmax(logits)
