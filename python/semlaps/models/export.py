"""ONNX export of the per-frame LPN step.

One graph does what runs for each new frame: the encoder of the current frame, the
re-projection of the cached prior views, the fusion and the decoder. The slot axis of
the prior inputs is dynamic, so the runtime passes only the views it uses (the cost
grows with them); `prior_valid` marks filled slots, so an empty slot (all the runtime
passes for a first frame) works too. `slots` M is the most the runtime keeps. It returns the
class logits at the decoder's resolution, stride 4 (the runtime takes their softmax natively,
as onnxruntime's Softmax over the class axis was most of the graph's time, and fusion reads
them there; exports before upsampled them to the input size, which cost a 16 times larger
softmax and probability image for no new information), and the current frame's cache
entry (its latent priors, or its stride-4 logits for late fusion), which the runtime
keeps for later frames.

The warp's bilinear `grid_sample` nodes are rewritten as row gathers
(`gather_sampling`), which onnxruntime runs about 2.7 times faster on CPU.

The file's metadata (key `semlaps`) holds what the runtime needs: the config, the
input size, the slot count and the shapes of the cached maps.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..classes import CLASS_NAMES
from .lpn import LPN, STRIDES

ONNX_FORMAT = "semlaps-lpn-onnx"
ONNX_VERSION = 1
OPSET = 18  # ScatterElements with min/max reduction (the splat warp) needs 18


def cache_strides(model: LPN) -> tuple[int, ...]:
    """Strides of the maps a frame leaves for later frames."""
    return {"latent": STRIDES, "logits": (4,), "none": ()}[model.config.fusion]


def cache_channels(model: LPN) -> tuple[int, ...]:
    cfg = model.config
    return {"latent": cfg.latent_channels, "logits": (cfg.num_classes,), "none": ()}[cfg.fusion]


class FrameStep(nn.Module):
    """The exported computation; see the module doc. Inputs (batch 1): rgb (1, 3, H, W)
    in [0, 1], depth (1, 1, H, W) metres, k (1, 3, 3), pose (1, 4, 4); per slot:
    prior_depth (1, M, 1, H, W), prior_pose (1, M, 4, 4), prior_valid (1, M), and one
    prior map per cached level (1, M, C, H/s, W/s)."""

    def __init__(self, model: LPN):
        super().__init__()
        self.model = model.eval()
        self.strides = cache_strides(model)

    def forward(self, rgb, depth, k, pose, prior_depth, prior_pose, prior_valid, *priors):
        m = self.model
        latents = m.encode(rgb, depth)
        fusion = m.config.fusion
        if fusion == "latent":
            fused = m.fuse(latents, list(priors), self.strides, depth, prior_depth, k, pose, prior_pose, prior_valid)
            logits4, cache = m.decode(fused), latents
        elif fusion == "logits":
            own4 = m.decode(latents)
            fused = m.fuse([own4], list(priors), self.strides, depth, prior_depth, k, pose, prior_pose, prior_valid)
            logits4, cache = fused[0], [own4]
        else:
            logits4, cache = m.decode(latents), []
        return (logits4, *cache)


def example_inputs(model: LPN, size: tuple[int, int], slots: int) -> tuple[torch.Tensor, ...]:
    h, w = size
    k = torch.tensor([[[0.9 * w, 0.0, w / 2 - 0.5], [0.0, 0.9 * w, h / 2 - 0.5], [0.0, 0.0, 1.0]]])
    pose = torch.eye(4)[None]
    priors = [
        torch.zeros(1, slots, c, h // s, w // s)
        for c, s in zip(cache_channels(model), cache_strides(model), strict=True)
    ]
    return (
        torch.rand(1, 3, h, w),
        torch.full((1, 1, h, w), 2.0),
        k,
        pose,
        torch.full((1, slots, 1, h, w), 2.0),
        pose[:, None].repeat(1, slots, 1, 1),
        torch.zeros(1, slots),
        *priors,
    )


def input_names(model: LPN) -> list[str]:
    return ["rgb", "depth", "k", "pose", "prior_depth", "prior_pose", "prior_valid"] + [
        f"prior_s{s}" for s in cache_strides(model)
    ]


def output_names(model: LPN) -> list[str]:
    return ["logits"] + [f"cache_s{s}" for s in cache_strides(model)]


def metadata(model: LPN, size: tuple[int, int], slots: int, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    h, w = size
    return {
        "format": ONNX_FORMAT,
        "version": ONNX_VERSION,
        "config": model.config.to_dict(),
        "name": model.config.name,
        "height": h,
        "width": w,
        "slots": slots,
        "cache": [
            {"name": f"s{s}", "stride": s, "channels": c, "height": h // s, "width": w // s}
            for c, s in zip(cache_channels(model), cache_strides(model), strict=True)
        ],
        "classes": list(CLASS_NAMES),
        "scores": "logits",  # the first output; exports before it had probabilities
        **(extra or {}),
    }


def write_onnx(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    path: Path,
    inputs: Sequence[str],
    outputs: Sequence[str],
    dynamic_axes: dict[str, dict[int, str]],
    meta: dict[str, Any],
) -> None:
    """Exports `module` (in eval mode) to `path` with `meta` as JSON under the metadata
    key `semlaps`, its bilinear GridSample nodes as row gathers (`gather_sampling`);
    written to a temporary file first, so a failed export leaves nothing."""
    import onnx

    from .gather_sampling import replace_grid_samples

    path = Path(path)
    tmp = path.with_suffix(".tmp.onnx")
    try:
        # The TorchScript exporter (dynamo=False) needs no onnxscript; its tracer warns
        # about the shape checks and constants, which are constant for a fixed input size.
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                module,
                example,
                str(tmp),
                input_names=list(inputs),
                output_names=list(outputs),
                opset_version=OPSET,
                dynamo=False,
                dynamic_axes=dynamic_axes,
            )
        proto = onnx.load(str(tmp))
        replace_grid_samples(proto)
        entry = proto.metadata_props.add()
        entry.key, entry.value = "semlaps", json.dumps(meta)
        onnx.save(proto, str(path))
    finally:
        tmp.unlink(missing_ok=True)


def export_onnx(
    model: LPN, path: Path, size: tuple[int, int] = (240, 320), slots: int = 6, extra: dict[str, Any] | None = None
) -> Path:
    """Writes the per-frame step of `model` for `size` (H, W) inputs and `slots` prior
    views (0 for a single-view model) to `path`."""
    h, w = size
    if h % 16 or w % 16:
        raise ValueError(f"export size must be a multiple of 16 in both directions, got {w}x{h}")
    if model.config.fusion == "none":
        slots = 0
    elif slots < 1:
        raise ValueError(f"a multi-view model needs at least one prior slot, got {slots}")
    step = FrameStep(model).eval()  # the exporter restores this mode afterwards
    write_onnx(
        step,
        example_inputs(model, size, max(slots, 1) if slots else 0),
        Path(path),
        input_names(model),
        output_names(model),
        {name: {1: "slots"} for name in input_names(model) if name.startswith("prior")},
        metadata(model, size, slots, extra),
    )
    return path
