"""The generator against its own ground truth."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest
from plyfile import PlyData
from scipy.spatial import cKDTree

from helpers import backproject, point_mesh_distance
from semlaps import _core
from semlaps.classes import CLASS_NAMES, nyu40_to_scannet20
from semlaps.synthetic import ROOM_KINDS, SyntheticSequence

FRAMES = (0, 60, 120)


@pytest.fixture(scope="module")
def gt(walk):
    return walk.scene.gt_mesh()


def _points_and_labels(walk, frames):
    pts, labels = [], []
    for i in frames:
        f = walk.render(i)
        p, flat = backproject(f.depth_mm.astype(np.float64) / 1000.0, walk.intrinsics, f.pose)
        pts.append(p)
        labels.append(f.nyu40.ravel()[flat])
    return np.concatenate(pts), np.concatenate(labels)


def test_backprojected_depth_lands_on_the_gt_mesh(walk, gt):
    pts, _ = _points_and_labels(walk, FRAMES)
    rng = np.random.default_rng(0)
    sample = pts[rng.choice(len(pts), size=min(20000, len(pts)), replace=False)]
    d = point_mesh_distance(sample, gt["vertices"], gt["faces"])
    assert np.median(d) < 0.002, f"median {np.median(d) * 1000:.2f} mm"
    assert np.quantile(d, 0.95) < 0.01


def test_rendered_labels_agree_with_nearest_gt_vertex(walk, gt):
    pts, labels = _points_and_labels(walk, FRAMES)
    _, idx = cKDTree(gt["vertices"].astype(np.float64)).query(pts)
    agree = np.mean(gt["labels"][idx] == labels)
    assert agree >= 0.99, f"only {agree:.4f} of pixels agree"


def test_frames_show_the_room_and_its_furniture(walk):
    f = walk.render(30)
    present = set(np.unique(f.nyu40).tolist())
    assert {1, 2} <= present, "wall and floor are in view"
    assert (f.depth_mm > 0).mean() > 0.95
    assert f.color.std() > 10, "the image is not flat"


def test_every_scannet_class_occurs_across_room_kinds():
    seen = set()
    for kind in ROOM_KINDS:
        for seed in range(4):
            seen |= {c for _, c in _core.SyntheticScene(seed, kind).objects()}
    ours = set(nyu40_to_scannet20(np.array(sorted(seen))).tolist())
    missing = [CLASS_NAMES[c] for c in range(1, 21) if c not in ours]
    assert not missing, f"classes never generated: {missing}"


def test_same_seed_gives_the_same_bytes(tmp_path):
    def write(seed, name):
        return SyntheticSequence(seed=seed, frames=3, width=96, height=72, sensor="d455").write_scannet(tmp_path / name)

    a, b, c = write(7, "a"), write(7, "b"), write(8, "c")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 15
    match, mismatch, errors = filecmp.cmpfiles(a, b, [str(f) for f in files], shallow=False)
    assert not mismatch and not errors
    assert (a / "depth" / "0.png").read_bytes() != (c / "depth" / "0.png").read_bytes()


def test_gt_mesh_ply_has_scannet_properties(tmp_path, walk, gt):
    path = tmp_path / "mesh.ply"
    walk.scene.write_gt_mesh(path)
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    assert names == ["x", "y", "z", "red", "green", "blue", "alpha", "label", "instance"]
    assert v.count == len(gt["vertices"]) and ply["face"].count == len(gt["faces"])
    assert np.array_equal(v["label"], gt["labels"])
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), gt["vertices"])
    edges = gt["vertices"][gt["faces"][:, 1]] - gt["vertices"][gt["faces"][:, 0]]
    assert np.median(np.linalg.norm(edges, axis=1)) == pytest.approx(0.02, abs=0.004)


def _plane(z: float, n: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    return np.full((n // 500, 500), z, np.float32), np.ones((n // 500, 500), np.float32)


@pytest.mark.parametrize("z", [1.0, 3.0])
def test_kinect_noise_statistics(z):
    depth, inc = _plane(z)
    mm = _core.apply_depth_noise(depth, inc, "kinect", seed=1)
    err = mm.astype(np.float64) / 1000.0 - z
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    step = z * z / (580 * 0.075) / 8  # disparity quantisation at depth z
    expected = np.sqrt(sigma**2 + step**2 / 12)
    assert abs(err.mean()) < 1e-3
    assert err.std() == pytest.approx(expected, rel=0.05)


def test_d455_is_noisier_and_has_holes_and_range_limits():
    depth, inc = _plane(2.0)
    d455 = _core.apply_depth_noise(depth, inc, "d455", seed=2).astype(np.float64) / 1000.0
    valid = d455 > 0
    assert 0.001 < 1 - valid.mean() < 0.2, "holes punched"
    assert d455[valid].std() == pytest.approx(0.0025 * 4.0, rel=0.05)
    far = _core.apply_depth_noise(np.full((10, 10), 9.0, np.float32), np.ones((10, 10), np.float32), "d455")
    assert (far == 0).all(), "beyond 8 m is invalid"


def test_exact_sensor_is_the_rounded_truth():
    depth = np.array([[1.2344, 0.0], [2.0006, 7.5]], np.float32)
    mm = _core.apply_depth_noise(depth, np.ones_like(depth), "exact")
    assert mm.tolist() == [[1234, 0], [2001, 7500]]


def test_bad_arguments_raise_clear_errors(walk):
    with pytest.raises(ValueError, match="unknown depth sensor"):
        _core.apply_depth_noise(np.ones((4, 4), np.float32), np.ones((4, 4), np.float32), "lidar")
    with pytest.raises(ValueError, match="same shape"):
        _core.apply_depth_noise(np.ones((4, 4), np.float32), np.ones((4, 5), np.float32), "kinect")
    with pytest.raises(ValueError, match="unknown room kind"):
        _core.SyntheticScene(1, "garage")
    with pytest.raises(ValueError, match="not rigid"):
        walk.scene.render(np.diag([2.0, 1, 1, 1]), walk.intrinsics, 32, 24)
    with pytest.raises(ValueError, match="shape"):
        walk.scene.render(np.eye(3), walk.intrinsics, 32, 24)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        walk.scene.render(np.eye(4), np.zeros((3, 3)), 32, 24)
    with pytest.raises(ValueError, match="image size"):
        walk.scene.render(np.eye(4), walk.intrinsics, 0, 24)
    with pytest.raises(ValueError, match="max_edge"):
        walk.scene.gt_mesh(0.0)
    with pytest.raises(OSError):
        walk.scene.write_gt_mesh("/nonexistent-folder/mesh.ply")
