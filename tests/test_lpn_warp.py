"""Latent re-projection: features painted on surfaces land on the same surface points in
the other view, occluded points are masked, gradients reach the source features."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import maximum_filter

torch = pytest.importorskip("torch", reason="the LPN needs the train extra (torch)")

from semlaps.models.warp import WARPS, fuse_views, level_depth, level_intrinsics  # noqa: E402
from semlaps.synthetic import SyntheticSequence  # noqa: E402

STRIDE = 2


def world_at_cells(depth: np.ndarray, k: np.ndarray, pose: np.ndarray, stride: int) -> np.ndarray:
    """(3, h, w) world coordinates of pixel (s*i + s//2, s*j + s//2) of each cell, from
    the full-resolution camera (independent of the code under test)."""
    o = stride // 2
    d = depth[o::stride, o::stride].astype(np.float64)
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    u, v = u * stride + o, v * stride + o
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * d, (v - k[1, 2]) / k[1, 1] * d, d], axis=0)
    return np.einsum("ij,jhw->ihw", pose[:3, :3], cam) + pose[:3, 3, None, None]


def occluded_in(src_depth: np.ndarray, k: np.ndarray, src_pose: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Cells whose world point lies more than 10 cm behind everything the source camera
    sees within 3 pixels of its projection (clearly occluded, not on an edge)."""
    cam = np.einsum("ij,jhw->ihw", src_pose[:3, :3].T, world - src_pose[:3, 3, None, None])
    z = cam[2]
    u = np.rint(k[0, 0] * cam[0] / z + k[0, 2]).astype(int)
    v = np.rint(k[1, 1] * cam[1] / z + k[1, 2]).astype(int)
    h, w = src_depth.shape
    inside = (z > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = np.zeros_like(z)
    seen[inside] = maximum_filter(src_depth, size=7)[v[inside], u[inside]]
    return inside & (seen > 0) & (z > seen + 0.1)


@pytest.fixture(scope="module")
def two_views():
    # An office whose desk and chair hide parts of the floor and walls between the views.
    seq = SyntheticSequence(seed=2, frames=121, width=320, height=240, sensor="exact")
    frames = [seq.render(i) for i in (0, 40)]
    return seq.intrinsics, frames


def _tensors(k, frames):
    t = torch.float32
    depth = [torch.from_numpy(f.depth_exact).to(t)[None, None] for f in frames]
    pose = [torch.from_numpy(f.pose).to(t)[None] for f in frames]
    return torch.from_numpy(k).to(t)[None], depth, pose


@pytest.mark.parametrize("name", sorted(WARPS))
def test_painted_surface_points_land_on_the_same_point(two_views, name):
    k, (ref, src) = two_views
    kt, (ref_d, src_d), (ref_p, src_p) = _tensors(k, (ref, src))
    src_world = world_at_cells(src.depth_exact, k, src.pose, STRIDE)
    ref_world = world_at_cells(ref.depth_exact, k, ref.pose, STRIDE)
    feat = torch.from_numpy(src_world).float()[None].requires_grad_(True)
    warped, mask = WARPS[name](
        feat, level_depth(src_d, STRIDE), level_depth(ref_d, STRIDE), level_intrinsics(kt, STRIDE), ref_p, src_p
    )
    m = mask[0, 0].numpy() > 0
    err = np.linalg.norm(warped[0].detach().numpy() - ref_world, axis=0)[m]
    # One cell is 2 px, about 2 cm at 3 m; bilinear lookups across edges add a few outliers.
    assert m.mean() > 0.3, f"{name}: only {m.mean():.1%} of cells warped"
    assert np.median(err) < 0.02, f"{name}: median error {np.median(err):.3f} m"
    assert np.mean(err < 0.1) > 0.97, f"{name}: {np.mean(err >= 0.1):.1%} of warped cells off by > 10 cm"
    # Occluded surface points (behind something in the source view) are masked out.
    occluded = occluded_in(src.depth_exact, k, src.pose, ref_world)
    assert occluded.sum() > 500, "the two views should have occlusions between them"
    assert m[occluded].mean() < 0.02, f"{name}: {m[occluded].mean():.1%} of occluded cells kept"
    # Gradients reach the source features, only through the cells that were used.
    warped.sum().backward()
    assert feat.grad is not None and feat.grad.abs().sum() > 0
    assert np.isfinite(feat.grad.numpy()).all()


def test_warps_agree_where_both_are_valid(two_views):
    k, (ref, src) = two_views
    kt, (ref_d, src_d), (ref_p, src_p) = _tensors(k, (ref, src))
    feat = torch.from_numpy(world_at_cells(src.depth_exact, k, src.pose, 4)).float()[None]
    args = (level_depth(src_d, 4), level_depth(ref_d, 4), level_intrinsics(kt, 4), ref_p, src_p)
    wb, mb = WARPS["backward"](feat, *args)
    ws, ms = WARPS["splat"](feat, *args)
    both = (mb * ms)[0, 0].numpy() > 0
    assert both.mean() > 0.3
    diff = np.linalg.norm((wb - ws)[0].numpy(), axis=0)[both]
    assert np.median(diff) < 0.05


def test_identity_pose_returns_the_features():
    depth = torch.full((1, 1, 12, 16), 2.0)
    depth[..., :3, :] = 0.0  # invalid rows stay masked
    k = torch.tensor([[[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]]])
    pose = torch.eye(4)[None]
    feat = torch.randn(1, 5, 12, 16)
    for warp in WARPS.values():
        warped, mask = warp(feat, depth, depth, k, pose, pose)
        assert torch.equal(mask[0, 0], (depth[0, 0] > 0).float())
        assert torch.allclose(warped, feat * mask, atol=1e-5)


def test_fusion_is_the_average_over_valid_views():
    ref = torch.ones(1, 2, 3, 3)
    warped = torch.zeros(1, 2, 2, 3, 3)
    masks = torch.zeros(1, 2, 1, 3, 3)
    warped[0, 0, :, 0, 0], masks[0, 0, :, 0, 0] = 4.0, 1.0
    warped[0, 1, :, 0, 0], masks[0, 1, :, 0, 0] = 7.0, 1.0
    warped[0, 1, :, 1, 1], masks[0, 1, :, 1, 1] = 3.0, 1.0
    fused = fuse_views(ref, warped, masks)
    assert fused[0, 0, 0, 0] == pytest.approx(4.0)  # (1 + 4 + 7) / 3
    assert fused[0, 0, 1, 1] == pytest.approx(2.0)  # (1 + 3) / 2
    assert fused[0, 0, 2, 2] == pytest.approx(1.0)  # no other view
