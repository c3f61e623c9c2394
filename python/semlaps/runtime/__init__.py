"""Inference without torch: onnxruntime sessions of the exported networks."""

from .lpn import LPNRuntime, ModelError, Prediction
from .segconv import SegConvRuntime

__all__ = ["LPNRuntime", "ModelError", "Prediction", "SegConvRuntime"]
