"""N-view training samples from RGB-D sequences.

A sample is a frame every `step` frames plus its N-1 nearest frames on the same grid
within `window` frames, in random order with a random reference view. Augmentation is
the same geometric transform for all views of a sample (scale + crop, horizontal
flip), with intrinsics and poses updated so that the views still re-project onto each
other; colour jitter and blur are drawn per view (they do not touch geometry).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.transforms.v2 import functional as TF

from .. import _core
from ..datasets import Dataset, DatasetError
from ..geometry import scale_intrinsics

# Mirroring the image mirrors the camera's x axis: poses become F T F with F = diag(-1, 1, 1, 1).
_MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Augment:
    scale: tuple[float, float] = (1.0, 1.3)
    flip: float = 0.5
    blur: float = 0.3
    jitter: float = 0.2


def view_groups(length: int, views: int, step: int, window: int) -> list[list[int]]:
    """For each frame on the grid 0, step, 2*step, ...: itself followed by its views-1
    nearest grid frames within `window` (ties: the earlier one). Frames without
    enough neighbours are left out."""
    if views < 1 or step < 1 or window < 0:
        raise ValueError(f"need views >= 1, step >= 1, window >= 0, got {views}, {step}, {window}")
    grid = list(range(0, length, step))
    groups = []
    for c in grid:
        near = sorted((abs(g - c), g) for g in grid if g != c and abs(g - c) <= window)
        if len(near) >= views - 1:
            groups.append([c, *[g for _, g in near[: views - 1]]])
    return groups


def _resize(x: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    if tuple(x.shape[-2:]) == size:
        return x
    if mode == "nearest":
        return F.interpolate(x[None].float(), size=size, mode="nearest-exact")[0].to(x.dtype)
    return F.interpolate(x[None], size=size, mode="bilinear", align_corners=False, antialias=True)[0]


class MultiViewSamples(torch.utils.data.Dataset):
    """Samples of `views` frames from `datasets`, resized to `size` (H, W), then
    augmented (when `augment` is given) and cropped to `crop` (default: `size`)."""

    def __init__(
        self,
        datasets: Sequence[Dataset],
        views: int = 3,
        step: int = 20,
        window: int = 80,
        size: tuple[int, int] = (240, 320),
        crop: tuple[int, int] | None = None,
        augment: Augment | None = None,
        seed: int = 0,
    ):
        self.datasets, self.views, self.size = list(datasets), views, size
        self.crop = crop or size
        if any(c % 16 for c in (*self.size, *self.crop)):
            raise ValueError(f"image size {size} and crop {self.crop} must be multiples of 16")
        if self.crop[0] > size[0] or self.crop[1] > size[1]:
            raise ValueError(f"crop {self.crop} is larger than the image size {size}")
        self.augment, self.seed, self.epoch = augment, seed, 0
        self.items = [(d, g) for d, ds in enumerate(self.datasets) for g in view_groups(len(ds), views, step, window)]
        if not self.items:
            lengths = ", ".join(str(len(d)) for d in self.datasets)
            raise DatasetError(
                f"no {views}-view sample fits: sequences of {lengths} frames with step {step} and window {window}"
            )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        d, group = self.items[i]
        ds = self.datasets[d]
        rgb, depth, labels, ks, poses = [], [], [], [], []
        for index in group:
            f = ds[index]
            if f.labels is None:
                raise DatasetError(f"{ds.name}: frame {f.index} has no label image; training needs labels")
            h, w = f.size
            ks.append(scale_intrinsics(f.intrinsics, self.size[1] / w, self.size[0] / h))
            rgb.append(_resize(torch.from_numpy(f.color).permute(2, 0, 1).float() / 255.0, self.size, "bilinear"))
            d = _resize(torch.from_numpy(f.depth)[None], self.size, "nearest")[0].numpy()
            # The runtime's input conditioning (LPNRuntime): one-pixel depth gaps filled.
            depth.append(torch.from_numpy(_core.fill_thin_depth_holes(np.ascontiguousarray(d, dtype=np.float32)))[None])
            labels.append(_resize(torch.from_numpy(f.labels.astype(np.int64))[None], self.size, "nearest"))
            poses.append(f.pose)
        rgb_t, depth_t, labels_t = torch.stack(rgb), torch.stack(depth), torch.stack(labels)[:, 0]
        k, pose = np.stack(ks), np.stack(poses)
        rgb_t, depth_t, labels_t, k, pose = self._geometry(rng, rgb_t, depth_t, labels_t, k, pose)
        if self.augment is not None:
            rgb_t = torch.stack([self._photometric(rng, im) for im in rgb_t])
        order = rng.permutation(len(group)) if self.augment is not None else np.arange(len(group))
        ref = int(rng.integers(len(group))) if self.augment is not None else 0
        o = torch.from_numpy(order)
        return {
            "rgb": rgb_t[o].contiguous(),
            "depth": depth_t[o].contiguous(),
            "labels": labels_t[o].contiguous(),
            "k": torch.from_numpy(k[order]).float(),
            "pose": torch.from_numpy(pose[order]).float(),
            "ref": torch.tensor(ref),
        }

    def _geometry(self, rng, rgb, depth, labels, k, pose):
        h, w = self.size
        ch, cw = self.crop
        aug = self.augment
        s = float(rng.uniform(*aug.scale)) if aug is not None else 1.0
        sh, sw = max(round(h * s), ch), max(round(w * s), cw)
        if (sh, sw) != (h, w):
            rgb = F.interpolate(rgb, size=(sh, sw), mode="bilinear", align_corners=False)
            depth = F.interpolate(depth, size=(sh, sw), mode="nearest-exact")
            labels = F.interpolate(labels[:, None].float(), size=(sh, sw), mode="nearest-exact")[:, 0].long()
            k = np.stack([scale_intrinsics(m, sw / w, sh / h) for m in k])
        if aug is not None:
            y0, x0 = int(rng.integers(sh - ch + 1)), int(rng.integers(sw - cw + 1))
        else:
            y0, x0 = (sh - ch) // 2, (sw - cw) // 2
        rgb, depth = rgb[..., y0 : y0 + ch, x0 : x0 + cw], depth[..., y0 : y0 + ch, x0 : x0 + cw]
        labels = labels[..., y0 : y0 + ch, x0 : x0 + cw]
        k = k.copy()
        k[:, 0, 2] -= x0
        k[:, 1, 2] -= y0
        if aug is not None and rng.random() < aug.flip:
            rgb, depth, labels = rgb.flip(-1), depth.flip(-1), labels.flip(-1)
            k[:, 0, 2] = cw - 1 - k[:, 0, 2]
            pose = _MIRROR @ pose @ _MIRROR
        return rgb, depth, labels, k, pose

    def _photometric(self, rng, im: torch.Tensor) -> torch.Tensor:
        aug = self.augment
        assert aug is not None
        j = aug.jitter
        im = TF.adjust_brightness(im, float(rng.uniform(1 - j, 1 + j)))
        im = TF.adjust_contrast(im, float(rng.uniform(1 - j, 1 + j)))
        im = TF.adjust_saturation(im, float(rng.uniform(1 - j, 1 + j)))
        if rng.random() < aug.blur:
            sigma = float(rng.uniform(0.1, 1.5))
            im = TF.gaussian_blur(im, kernel_size=[5, 5], sigma=[sigma, sigma])
        return im.clamp(0.0, 1.0)
