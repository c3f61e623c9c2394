"""Inference without torch: onnxruntime sessions of the exported networks."""

from .lpn import LPNRuntime, ModelError, Prediction

__all__ = ["LPNRuntime", "ModelError", "Prediction"]
