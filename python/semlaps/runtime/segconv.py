"""SegConvNet inference with onnxruntime (numpy only, no torch)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .lpn import ModelError, open_session

ONNX_FORMAT = "semlaps-segconv-onnx"
INPUT_NAMES = ("features", "centres", "normals", "covariances", "neighbours")


class SegConvRuntime:
    """Class probabilities (S, 21) of segments from their SegConvNet inputs
    (`semlaps.segments.segconv_inputs`)."""

    def __init__(self, model: str | Path, threads: int | None = None):
        self.path = Path(model)
        self.session = open_session(self.path, threads=threads)
        raw = self.session.get_modelmeta().custom_metadata_map.get("semlaps")
        meta = json.loads(raw) if raw else {}
        if meta.get("format") != ONNX_FORMAT:
            raise ModelError(f"{self.path}: not a semlaps SegConvNet export")
        self.k = int(meta["k"])
        self.in_features = int(meta["config"]["in_features"])

    def __call__(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        f, nb = inputs["features"], inputs["neighbours"]
        s = len(f)
        if f.shape != (s, self.in_features):
            raise ValueError(f"expected features of shape (S, {self.in_features}), got {f.shape}")
        if nb.shape != (s, self.k):
            raise ValueError(f"this model takes K = {self.k} neighbours per segment, got shape {nb.shape}")
        if nb.size and (nb.min() < 0 or nb.max() >= s):
            raise ValueError("neighbour indices must lie in 0..S-1")
        if not np.isfinite(inputs["covariances"]).all():
            raise ValueError("segment covariances must be finite")
        feed = {name: np.ascontiguousarray(inputs[name], np.int64 if name == "neighbours" else np.float32)
                for name in INPUT_NAMES}  # fmt: skip
        logits = self.session.run(None, feed)[0]
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)
