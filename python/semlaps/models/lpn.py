"""The Latent Prior Network (paper, "Latent Prior Network", Fig. 3).

RGB and depth go through two MobileNetV3 encoders (dilated: output stride 16); SSMA
blocks fuse them at strides 4, 8 and 16, and each fused map feeds the next RGB stage.
ASPP follows the last level. 1x1 projections of the three levels are the *latent
priors*: the per-frame state that is re-projected between views and averaged with the
reference view's own (`warp.fuse_views`) before a light decoder predicts 21 classes.

`encode` runs once per frame and `decode` once per prediction, which is what the
sequential runtime needs; `forward` is the N-view training pass.
"""

from __future__ import annotations

import pickle
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import mobilenet_v3_large, mobilenet_v3_small
from torchvision.models.segmentation.deeplabv3 import ASPP

from ..classes import NUM_CLASSES
from .warp import WARPS, fuse_views, level_depth, level_intrinsics

STRIDES = (4, 8, 16)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = {"large": mobilenet_v3_large, "small": mobilenet_v3_small}
# What is averaged across views: the latent priors (LPN), nothing (single view,
# "LPN-base"), or the stride-4 logits (late fusion, like MVCNet).
FUSIONS = ("latent", "none", "logits")


@dataclass(frozen=True)
class LPNConfig:
    """Everything that decides the architecture; stored in checkpoints and ONNX files."""

    backbone: str = "large"
    depth_encoder: bool = True  # False: RGB-only features (depth still drives re-projection)
    fusion: str = "latent"
    warp: str = "backward"  # "backward" (grid_sample + occlusion test) or "splat" (z-buffer)
    num_classes: int = NUM_CLASSES
    latent_channels: tuple[int, int, int] = (32, 64, 128)
    aspp_rates: tuple[int, int, int] = (3, 6, 9)
    decoder_channels: int = 96
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone '{self.backbone}', expected one of: {', '.join(BACKBONES)}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"unknown fusion '{self.fusion}', expected one of: {', '.join(FUSIONS)}")
        if self.warp not in WARPS:
            raise ValueError(f"unknown warp '{self.warp}', expected one of: {', '.join(WARPS)}")

    @property
    def name(self) -> str:
        kind = {"latent": "lpn", "none": "lpn-base", "logits": "late-fusion"}[self.fusion]
        return f"{kind}-{self.backbone}-{'rgbd' if self.depth_encoder else 'rgb'}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["latent_channels"], d["aspp_rates"] = list(self.latent_channels), list(self.aspp_rates)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LPNConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"LPN config has unknown keys: {', '.join(sorted(unknown))}")
        d = dict(d)
        for key in ("latent_channels", "aspp_rates"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


class Encoder(nn.Module):
    """A dilated MobileNetV3 cut into three stages ending at strides 4, 8 and 16. The
    final 1x1 expansion conv (576/960 channels) is left out: SSMA over it would cost
    more parameters than the rest of the network."""

    def __init__(self, backbone: str, in_channels: int, weights: Path | None = None):
        super().__init__()
        net = BACKBONES[backbone](weights=None, dilated=True)
        if weights is not None:
            wrong = ValueError(f"{weights}: not MobileNetV3-{backbone.capitalize()} weights")
            try:
                state = torch.load(weights, map_location="cpu", weights_only=True)
                missing, unexpected = net.load_state_dict(state, strict=False)
            except (RuntimeError, OSError, pickle.UnpicklingError) as e:  # shape mismatch, unreadable file
                raise wrong from e
            if [k for k in missing if k.startswith("features")] or unexpected:
                raise wrong
        features = net.features[:-1]
        if in_channels != 3:
            stem = features[0][0]
            conv = nn.Conv2d(in_channels, stem.out_channels, 3, stride=2, padding=1, bias=False)
            with torch.no_grad():
                conv.weight.copy_(stem.weight.mean(dim=1, keepdim=True).expand_as(conv.weight))
            features[0][0] = conv
        starts = [i for i, block in enumerate(features) if getattr(block, "_is_cn", False)]
        # starts[1] begins stride 8, starts[2] begins stride 16.
        self.stages = nn.ModuleList([features[: starts[1]], features[starts[1] : starts[2]], features[starts[2] :]])
        self.channels = [int(stage[-1].out_channels) for stage in self.stages]


class SSMA(nn.Module):
    """Self-supervised model adaptation fusion: a bottlenecked gate re-weights the
    concatenated RGB and depth features, a 3x3 conv maps them back to `out` channels."""

    def __init__(self, rgb: int, depth: int, out: int):
        super().__init__()
        both = rgb + depth
        mid = max(both // 6, 4)
        self.gate = nn.Sequential(
            nn.Conv2d(both, mid, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(mid, both, 3, padding=1), nn.Sigmoid()
        )
        self.out = nn.Sequential(nn.Conv2d(both, out, 3, padding=1, bias=False), nn.BatchNorm2d(out))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        x = torch.cat([rgb, depth], dim=1)
        return self.out(x * self.gate(x))


def _separable(cin: int, cout: int) -> nn.Sequential:
    """Depthwise 5x5 + pointwise 1x1, each with BN and ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cin, 5, padding=2, groups=cin, bias=False),
        nn.BatchNorm2d(cin),
        nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _project(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Decoder(nn.Module):
    """x16 -> upsample, + x8 -> separable convs -> upsample, + x4 -> separable convs ->
    1x1 to classes; returns stride-4 logits."""

    def __init__(self, latent: tuple[int, int, int], width: int, classes: int):
        super().__init__()
        c4, c8, c16 = latent
        self.up8 = _separable(c16 + c8, width)
        self.up4 = _separable(width + c4, width)
        self.head = nn.Sequential(_separable(width, width), nn.Conv2d(width, classes, 1))

    def forward(self, l4: torch.Tensor, l8: torch.Tensor, l16: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(l16, size=l8.shape[-2:], mode="bilinear", align_corners=False)
        x = self.up8(torch.cat([x, l8], dim=1))
        x = F.interpolate(x, size=l4.shape[-2:], mode="bilinear", align_corners=False)
        x = self.up4(torch.cat([x, l4], dim=1))
        return self.head(x)


class LPN(nn.Module):
    def __init__(self, config: LPNConfig | None = None, backbone_weights: Path | None = None):
        super().__init__()
        self.config = cfg = config or LPNConfig()
        self.rgb = Encoder(cfg.backbone, 3, backbone_weights)
        ch = self.rgb.channels
        if cfg.depth_encoder:
            self.depth = Encoder(cfg.backbone, 1, backbone_weights)
            self.ssma = nn.ModuleList([SSMA(c, c, c) for c in ch])
        self.aspp = ASPP(ch[2], list(cfg.aspp_rates), out_channels=256)
        c4, c8, c16 = cfg.latent_channels
        self.latent = nn.ModuleList([_project(ch[0], c4), _project(ch[1], c8), _project(256, c16)])
        self.decoder = Decoder(cfg.latent_channels, cfg.decoder_channels, cfg.num_classes)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # -- per frame -------------------------------------------------------------------
    def encode(self, rgb: torch.Tensor, depth: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, H, W) RGB in [0, 1] and (B, 1, H, W) metres -> latent priors at
        strides 4, 8, 16. H and W must be multiples of 16."""
        h, w = rgb.shape[-2:]
        if h % 16 or w % 16:
            raise ValueError(f"image size must be a multiple of 16 in both directions, got {w}x{h}")
        x = (rgb - self.mean) / self.std
        d = depth
        levels = []
        for i, stage in enumerate(self.rgb.stages):
            x = stage(x)
            if self.config.depth_encoder:
                d = self.depth.stages[i](d)
                x = self.ssma[i](x, d)
            levels.append(x)
        levels[2] = self.aspp(levels[2])
        return [proj(f) for proj, f in zip(self.latent, levels, strict=True)]

    def decode(self, latents: list[torch.Tensor]) -> torch.Tensor:
        """Latent priors -> stride-4 logits."""
        return self.decoder(*latents)

    @staticmethod
    def upsample(logits4: torch.Tensor) -> torch.Tensor:
        return F.interpolate(logits4, scale_factor=4.0, mode="bilinear", align_corners=False)

    def fuse(
        self,
        ref: list[torch.Tensor],
        priors: list[torch.Tensor],
        strides: tuple[int, ...],
        ref_depth: torch.Tensor,
        prior_depth: torch.Tensor,
        k: torch.Tensor,
        ref_pose: torch.Tensor,
        prior_pose: torch.Tensor,
        prior_valid: torch.Tensor,
    ) -> list[torch.Tensor]:
        """Averages each reference map with the V prior views' maps warped into it.
        ref[i]: (B, C, h, w); priors[i]: (B, V, C, h, w); prior_depth (B, V, 1, H, W);
        prior_pose (B, V, 4, 4); prior_valid (B, V) 0/1 (empty slots)."""
        warp = WARPS[self.config.warp]
        b, v = prior_pose.shape[:2]
        out = []
        for feat, prior, stride in zip(ref, priors, strides, strict=True):
            kl = level_intrinsics(k, stride)
            rd = level_depth(ref_depth, stride)
            pd = level_depth(prior_depth.flatten(0, 1), stride)
            c, h, w = feat.shape[1:]
            warped, mask = warp(
                prior.flatten(0, 1),
                pd,
                rd.repeat_interleave(v, dim=0),
                kl.repeat_interleave(v, dim=0),
                ref_pose.repeat_interleave(v, dim=0),
                prior_pose.flatten(0, 1),
            )
            slot = prior_valid.reshape(b * v, 1, 1, 1).to(feat.dtype)
            warped, mask = (warped * slot).view(b, v, c, h, w), (mask * slot).view(b, v, 1, h, w)
            out.append(fuse_views(feat, warped, mask))
        return out

    # -- training --------------------------------------------------------------------
    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, k: torch.Tensor, pose: torch.Tensor, ref: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """N-view pass. rgb (B, N, 3, H, W), depth (B, N, 1, H, W), k (B, N, 3, 3),
        pose (B, N, 4, 4), ref (B,) the reference view of each sample. Returns the
        reference prediction (B, classes, H, W), fused with the other views, and every
        view's own single-view prediction (B, N, classes, H, W)."""
        b, n = rgb.shape[:2]
        latents = self.encode(rgb.flatten(0, 1), depth.flatten(0, 1))
        own4 = self.decode(latents)
        own = self.upsample(own4).unflatten(0, (b, n))
        if self.config.fusion == "none" or n == 1:
            return own[torch.arange(b), ref], own
        # The other views of each sample, in order, excluding the reference.
        order = torch.arange(n, device=rgb.device).view(1, n).expand(b, n)
        others = order[order != ref.view(b, 1)].view(b, n - 1)
        rows = torch.arange(b, device=rgb.device).view(b, 1)

        def split(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            x = x.unflatten(0, (b, n))
            return x[torch.arange(b), ref], x[rows, others]

        ref_depth, prior_depth = split(depth.flatten(0, 1))
        ref_pose, prior_pose = split(pose.flatten(0, 1))
        ref_k = k[torch.arange(b), ref]
        valid = torch.ones(b, n - 1, device=rgb.device)
        if self.config.fusion == "latent":
            parts = [split(level) for level in latents]
            fused = self.fuse(
                [p[0] for p in parts],
                [p[1] for p in parts],
                STRIDES,
                ref_depth,
                prior_depth,
                ref_k,
                ref_pose,
                prior_pose,
                valid,
            )
            return self.upsample(self.decode(fused)), own
        r4, p4 = split(own4)
        fused = self.fuse([r4], [p4], (4,), ref_depth, prior_depth, ref_k, ref_pose, prior_pose, valid)
        return self.upsample(fused[0]), own
