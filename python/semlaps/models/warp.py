"""Differentiable re-projection of feature maps from a source view into a reference view.

Conventions: poses are (B, 4, 4) camera-to-world with OpenCV axes; intrinsics are the
(B, 3, 3) pinhole matrices of the full-resolution depth image; depth is (B, 1, H, W)
metres with 0 where invalid. A feature map at stride s has one cell per s x s pixels;
cell (i, j) stands for pixel (s*i + s//2, s*j + s//2), so `level_depth` samples depth
there and `level_intrinsics` maps camera rays to cell coordinates the same way.

Two warps with the same signature and output (warped features, 0/1 mask):
- `backward_warp` looks each reference cell up in the source view (bilinear
  `grid_sample`) and keeps it where the source depth there agrees with the re-projected
  depth (occlusion test);
- `forward_splat` moves each source cell into the reference view and keeps the nearest
  one per reference cell (a z-buffer), where its depth agrees with the reference depth.

Everything is plain torch (no matrix inverse, no custom ops) so that it exports to ONNX.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Depth agreement test: |z_a - z_b| < ABS + REL * z_a (metres).
DEPTH_TOLERANCE_ABS = 0.05
DEPTH_TOLERANCE_REL = 0.05
_MIN_Z = 1e-3


def level_depth(depth: torch.Tensor, stride: int) -> torch.Tensor:
    """(B, 1, H, W) -> (B, 1, H/stride, W/stride), the depth at each cell's pixel."""
    o = stride // 2
    return depth[:, :, o::stride, o::stride]


def level_intrinsics(k: torch.Tensor, stride: int) -> torch.Tensor:
    """(B, 3, 3) intrinsics in the cell coordinates of a stride-`stride` feature map:
    fx/s, fy/s and (c - s//2)/s (see the module doc)."""
    s, o = float(stride), float(stride // 2)
    scale = torch.tensor([[1 / s, 1 / s, 1 / s], [1 / s, 1 / s, 1 / s], [1.0, 1.0, 1.0]], dtype=k.dtype)
    shift = torch.tensor([[0.0, 0.0, -o / s], [0.0, 0.0, -o / s], [0.0, 0.0, 0.0]], dtype=k.dtype)
    return k * scale.to(k.device) + shift.to(k.device)


def relative_pose(to_pose: torch.Tensor, from_pose: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) transform from `from_pose`'s camera frame into `to_pose`'s, using the
    rigid inverse R^T, -R^T t (exportable, unlike a general matrix inverse)."""
    r_t = to_pose[:, :3, :3].transpose(1, 2)
    t = to_pose[:, :3, 3:]
    rot = r_t @ from_pose[:, :3, :3]
    trans = r_t @ (from_pose[:, :3, 3:] - t)
    return torch.cat([rot, trans], dim=2)  # (B, 3, 4)


def _backproject(depth: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """(B, 1, h, w) depth -> (B, 3, h*w) camera-frame points."""
    b, _, h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device),
        torch.arange(w, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    fx, fy = k[:, 0, 0].view(b, 1), k[:, 1, 1].view(b, 1)
    cx, cy = k[:, 0, 2].view(b, 1), k[:, 1, 2].view(b, 1)
    z = depth.reshape(b, h * w)
    x = (u.reshape(1, -1) - cx) / fx * z
    y = (v.reshape(1, -1) - cy) / fy * z
    return torch.stack([x, y, z], dim=1)


def _transform_project(rt: torch.Tensor, points: torch.Tensor, k: torch.Tensor):
    """Moves (B, 3, n) points by the (B, 3, 4) transform and projects them with `k`:
    returns pixel coordinates u, v and depth z, each (B, n)."""
    q = rt[:, :, :3] @ points + rt[:, :, 3:]
    z = q[:, 2]
    zs = torch.where(z > _MIN_Z, z, torch.ones_like(z))
    u = k[:, 0, 0:1] * q[:, 0] / zs + k[:, 0, 2:3]
    v = k[:, 1, 1:2] * q[:, 1] / zs + k[:, 1, 2:3]
    return u, v, z


def _agrees(z: torch.Tensor, measured: torch.Tensor) -> torch.Tensor:
    return (measured > 0) & ((z - measured).abs() < DEPTH_TOLERANCE_ABS + DEPTH_TOLERANCE_REL * z)


def backward_warp(
    src_feat: torch.Tensor,
    src_depth: torch.Tensor,
    ref_depth: torch.Tensor,
    k: torch.Tensor,
    ref_pose: torch.Tensor,
    src_pose: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Source features (B, C, h, w) seen from the reference view, and the (B, 1, h, w)
    mask of reference cells whose surface point the source view sees. Depths are at the
    feature map's resolution (`level_depth`), `k` in its cell coordinates."""
    b, c, h, w = src_feat.shape
    points = _backproject(ref_depth, k)
    u, v, z = _transform_project(relative_pose(src_pose, ref_pose), points, k)
    # align_corners=True: -1 and 1 are the centres of the first and last cells.
    grid = torch.stack([u * (2.0 / max(w - 1, 1)) - 1.0, v * (2.0 / max(h - 1, 1)) - 1.0], dim=-1).view(b, h, w, 2)
    warped = F.grid_sample(src_feat, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    # The nearest source cell must see this point, and so must the bilinear blend of the
    # four: across a depth edge the blend disagrees, so foreground and background
    # features are not mixed.
    nearest = F.grid_sample(src_depth, grid, mode="nearest", padding_mode="zeros", align_corners=True)
    blended = F.grid_sample(src_depth, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    valid = (
        (ref_depth.reshape(b, h * w) > 0)
        & (z > _MIN_Z)
        & inside
        & _agrees(z, nearest.view(b, h * w))
        & _agrees(z, blended.view(b, h * w))
    )
    mask = valid.to(src_feat.dtype).view(b, 1, h, w)
    return warped * mask, mask


def forward_splat(
    src_feat: torch.Tensor,
    src_depth: torch.Tensor,
    ref_depth: torch.Tensor,
    k: torch.Tensor,
    ref_pose: torch.Tensor,
    src_pose: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Same contract as `backward_warp`, by splatting: every source cell lands on the
    reference cell nearest its projection; per reference cell the nearest point wins
    (ties go to the higher source index, so the result is deterministic)."""
    b, c, h, w = src_feat.shape
    n = h * w
    points = _backproject(src_depth, k)
    u, v, z = _transform_project(relative_pose(ref_pose, src_pose), points, k)
    ui, vi = torch.round(u), torch.round(v)
    ok = (src_depth.reshape(b, n) > 0) & (z > _MIN_Z) & (ui >= 0) & (ui <= w - 1) & (vi >= 0) & (vi <= h - 1)
    # Invalid points go to a spare slot n, dropped at the end.
    target = torch.where(ok, vi * w + ui, torch.full_like(ui, n)).long()
    inf = torch.full((b, n + 1), float("inf"), dtype=z.dtype, device=z.device)
    # (The reshapes restore the rank that ONNX shape inference loses through the If
    # node the exporter wraps scatter_reduce in.)
    zbuf = inf.scatter_reduce(1, target, torch.where(ok, z, torch.full_like(z, float("inf"))), "amin").reshape(b, n + 1)
    wins = ok & (z <= zbuf.gather(1, target))
    index = torch.arange(n, device=z.device).view(1, n).expand(b, n)
    none = torch.full((b, n + 1), -1, dtype=torch.long, device=z.device)
    winner = none.scatter_reduce(1, target, torch.where(wins, index, torch.full_like(index, -1)), "amax")
    winner = winner.reshape(b, n + 1)[:, :n]
    hit = winner >= 0
    gathered = src_feat.reshape(b, c, n).gather(2, winner.clamp(min=0).view(b, 1, n).expand(b, c, n))
    valid = hit & _agrees(zbuf[:, :n], ref_depth.reshape(b, n)) & (ref_depth.reshape(b, n) > 0)
    mask = valid.to(src_feat.dtype).view(b, 1, h, w)
    return gathered.view(b, c, h, w) * mask, mask


WARPS = {"backward": backward_warp, "splat": forward_splat}


def fuse_views(ref_feat: torch.Tensor, warped: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Per-cell average of the reference features and the valid warped ones:
    (F_ref + sum_v m_v F_v) / (1 + sum_v m_v). `warped` is (B, V, C, h, w) with the masks
    (B, V, 1, h, w) already applied; V may be 0."""
    return (ref_feat + warped.sum(dim=1)) / (1.0 + masks.sum(dim=1))
