"""The TSDF voxel map against exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import point_mesh_distance
from semlaps import _core


@pytest.fixture(scope="module")
def fused(walk):
    vmap = _core.VoxelMap(voxel_size=0.02)
    for i in range(0, len(walk), 4):
        f = walk[i]
        up = vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        assert up["frame"] == vmap.frame_count and len(up["blocks"]) > 0
    return vmap, vmap.surface(min_weight=2.0)


def test_surface_voxels_lie_on_the_gt_mesh(walk, fused):
    _, s = fused
    gt = walk.scene.gt_mesh()
    assert len(s["centers"]) > 20000
    # Zero-crossing estimate: the voxel centre moved along its normal by its signed distance.
    points = s["centers"] - s["sdf"][:, None] * s["normals"]
    d = point_mesh_distance(points.astype(np.float64), gt["vertices"], gt["faces"])
    assert np.median(d) < 0.005, f"median {np.median(d) * 1000:.1f} mm"
    assert np.mean(d < 0.02) > 0.95, "within one voxel"  # measured 0.973


def test_floor_normals_point_up(walk, fused):
    _, s = fused
    sx, sy, _ = walk.scene.size
    c = s["centers"]
    # Open floor: low, and away from walls where furniture stands.
    floor = (c[:, 2] < 0.03) & (c[:, 0] > 1.0) & (c[:, 0] < sx - 1.0) & (c[:, 1] > 1.0) & (c[:, 1] < sy - 1.0)
    assert floor.sum() > 500
    angles = np.degrees(np.arccos(np.clip(s["normals"][floor, 2], -1, 1)))
    assert np.median(angles) < 2.0 and np.quantile(angles, 0.9) < 5.0


def test_incremental_surface_only_returns_changed_blocks(walk, fused):
    vmap = _core.VoxelMap()
    f0, f1 = walk[0], walk[60]
    vmap.integrate(f0.depth, f0.intrinsics, f0.pose)
    first = vmap.surface(since=0)
    up = vmap.integrate(f1.depth, f1.intrinsics, f1.pose)
    changed = vmap.surface(since=1)
    blocks = {tuple(b) for b in up["blocks"]}
    assert {tuple(v // 8) for v in changed["voxels"]} <= blocks
    assert 0 < len(changed["voxels"]) <= len(vmap.surface()["voxels"])
    assert len(first["voxels"]) > 0


def test_bad_input_is_refused_and_changes_nothing(walk):
    vmap = _core.VoxelMap()
    f = walk[0]
    with pytest.raises(ValueError, match="no valid pixel"):
        vmap.integrate(np.zeros_like(f.depth), f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="not rigid"):
        bad = f.pose.copy()
        bad[:3, :3] *= 2.0
        vmap.integrate(f.depth, f.intrinsics, bad)
    with pytest.raises(ValueError, match="colour must have shape"):
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color[:10])
    with pytest.raises(TypeError):
        vmap.integrate(f.depth.astype(np.float64), f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="max_blocks"):
        _core.VoxelMap(max_blocks=5).integrate(f.depth, f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="voxel_size"):
        _core.VoxelMap(voxel_size=0.0)
    assert vmap.block_count == 0 and vmap.frame_count == 0
