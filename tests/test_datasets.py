"""Readers: round trips through each layout, the real HoloLens sequence, bad input."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from helpers import rotation_to_quaternion
from semlaps.classes import nyu40_to_scannet20
from semlaps.datasets import (
    DatasetError,
    FolderDataset,
    ScanNetDataset,
    TUMDataset,
    detect_layout,
    open_dataset,
)
from semlaps.synthetic import SyntheticSequence


def test_classes_map_nyu40_to_the_benchmark_set():
    nyu = np.array([0, 1, 12, 13, 14, 16, 22, 24, 28, 33, 34, 36, 39, 40])
    assert nyu40_to_scannet20(nyu).tolist() == [0, 1, 12, 0, 13, 14, 0, 15, 16, 17, 18, 19, 20, 0]


def test_scannet_layout_reads_back_what_the_generator_wrote(scannet_dir):
    root, seq = scannet_dir
    ds = open_dataset(root)
    assert isinstance(ds, ScanNetDataset) and len(ds) == len(seq)
    for i in range(len(seq)):
        a, b = ds[i], seq[i]
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-8)
        np.testing.assert_allclose(a.intrinsics, b.intrinsics, atol=1e-6)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert np.abs(a.color.astype(int) - b.color.astype(int)).mean() < 3.0, "JPEG round trip"
        assert a.color.shape == (120, 160, 3) and a.depth.dtype == np.float32
    assert (ds[0].labels > 0).mean() > 0.9


def test_scannet_raw_label_ids_map_through_the_label_tsv(scannet_dir, tmp_path):
    src, seq = scannet_dir
    root = tmp_path / "scans" / "scene0005_00"
    shutil.copytree(src, root)
    # ScanNet's label-filt/ holds raw category ids; here raw id = 1000 + NYU40 id.
    (root / "label-filt").mkdir()
    for f in sorted((root / "label-nyu40").iterdir()):
        nyu = np.asarray(Image.open(f)).astype(np.uint16)
        Image.fromarray((nyu + 1000).astype(np.uint16)).save(root / "label-filt" / f.name)
    shutil.rmtree(root / "label-nyu40")
    with pytest.raises(DatasetError, match="give the label map"):
        ScanNetDataset(root)
    rows = ["id\traw_category\tcategory\tcount\tnyu40id"] + [f"{1000 + n}\tthing{n}\tthing\t1\t{n}" for n in range(41)]
    tsv = tmp_path / "scannetv2-labels.combined.tsv"  # two folders above the scene, as ScanNet has it
    tsv.write_text("\n".join(rows) + "\n")
    ds = ScanNetDataset(root)
    for i in range(len(seq)):
        np.testing.assert_array_equal(ds[i].labels, seq[i].labels)
    tsv.write_text("id\tname\n1\tx\n")
    with pytest.raises(DatasetError, match="needs tab-separated columns 'id' and 'nyu40id'"):
        ScanNetDataset(root, label_map=tsv)


def test_scannet_frames_sort_numerically_and_skip_invalid_poses(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    # Frame 10 sorts after 2 numerically (before it as text).
    for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt"), ("label-nyu40", "png")):
        shutil.copy(root / sub / f"3.{ext}", root / sub / f"10.{ext}")
    bad = np.loadtxt(root / "pose" / "1.txt")
    bad[0, 0] = -np.inf
    np.savetxt(root / "pose" / "1.txt", bad)
    with pytest.warns(UserWarning, match=r"skipped 1 frame.*\[1\]"):
        ds = ScanNetDataset(root)
    assert [ds[i].index for i in range(len(ds))] == [0, 2, 3, 10]


def test_scannet_colour_of_another_size_is_resized(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    big = Image.open(root / "color" / "0.jpg").resize((320, 240))
    big.save(root / "color" / "0.jpg")
    assert ScanNetDataset(root)[0].color.shape == (120, 160, 3)
    Image.new("RGB", (100, 100)).save(root / "color" / "0.jpg")
    with pytest.raises(DatasetError, match=r"0\.jpg.*aspect ratios differ"):
        ScanNetDataset(root)[0]


def _write_tum(root: Path, seq: SyntheticSequence, drop_rgb_of: int | None = None) -> None:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# colour images"], ["# depth images"], ["# ground truth"]
    for i in range(len(seq)):
        f = seq.render(i)
        t = 100.0 + i / 30.0
        Image.fromarray(f.color).save(root / "rgb" / f"{t:.6f}.png")
        depth5000 = np.round(f.depth_mm.astype(np.float64) * 5.0).astype(np.uint16)
        Image.fromarray(depth5000).save(root / "depth" / f"{t:.6f}.png")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
        if i != drop_rgb_of:
            rgb_lines.append(f"{t + 0.004:.6f} rgb/{t:.6f}.png")
        qx, qy, qz, qw = rotation_to_quaternion(f.pose[:3, :3])
        tx, ty, tz = f.pose[:3, 3]
        # Ground truth comes at a higher rate than the images, offset in time.
        for dt in (-0.011, 0.001, 0.012):
            gt_lines.append(f"{t + dt:.6f} {tx:.9f} {ty:.9f} {tz:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")


def test_tum_layout_associates_by_time(tmp_path):
    seq = SyntheticSequence(seed=9, frames=4, width=128, height=96, sensor="kinect")
    root = tmp_path / "rgbd_dataset_freiburg1_desk"
    _write_tum(root, seq, drop_rgb_of=2)
    assert detect_layout(root) == "tum"
    with pytest.warns(UserWarning, match="1 depth image"):
        ds = open_dataset(root)
    assert isinstance(ds, TUMDataset) and len(ds) == 3
    assert ds.intrinsics[0, 0] == pytest.approx(517.3)
    for j, i in enumerate([0, 1, 3]):
        a, b = ds[j], seq[i]
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-7)
        np.testing.assert_allclose(a.depth, b.depth, atol=1e-6)
        np.testing.assert_array_equal(a.color, b.color)
        assert a.timestamp == pytest.approx(100.0 + i / 30.0)


def test_hololens_sequence_reads(hololens):
    ds = open_dataset(hololens)
    assert isinstance(ds, FolderDataset) and len(ds) == 150
    f = ds[0]
    assert f.color.shape == (360, 540, 3) and f.depth.shape == (360, 540)
    assert f.intrinsics[0, 0] == pytest.approx(495.5677, abs=1e-3)
    assert 0.6 < (f.depth > 0).mean() < 0.95
    valid = f.depth[f.depth > 0]
    assert 0.5 < valid.min() and valid.max() < 7.0
    step = np.linalg.norm(ds[1].pose[:3, 3] - ds[0].pose[:3, 3])
    assert 0.0 < step < 0.3


def test_synthetic_spec_opens_without_files():
    ds = open_dataset("synthetic:seed=2,frames=3,width=64,height=48,sensor=d455")
    assert len(ds) == 3 and ds[2].depth.shape == (48, 64)
    with pytest.raises(DatasetError, match="unknown key 'colour'"):
        open_dataset("synthetic:colour=1")


# --- bad input ---------------------------------------------------------------------------


def test_unknown_layout_lists_the_known_ones(tmp_path):
    (tmp_path / "stuff").mkdir()
    with pytest.raises(DatasetError) as e:
        detect_layout(tmp_path / "stuff")
    for name in ("tum", "scannet", "folder", "synthetic"):
        assert name in str(e.value)
    with pytest.raises(DatasetError, match="no such file"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="unknown dataloader"):
        open_dataset(tmp_path, layout="kitti")


def test_missing_folder_is_named(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    shutil.rmtree(root / "intrinsic")
    with pytest.raises(DatasetError, match=r"intrinsic.*missing folder"):
        ScanNetDataset(root)


def test_truncated_image_is_refused(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    data = (root / "depth" / "1.png").read_bytes()
    (root / "depth" / "1.png").write_bytes(data[: len(data) // 2])
    ds = ScanNetDataset(root)
    ds[0]
    with pytest.raises(DatasetError, match=r"1\.png: unreadable or truncated"):
        ds[1]


def test_depth_of_the_wrong_dtype_is_refused(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    Image.new("L", (160, 120), 7).save(root / "depth" / "0.png")
    with pytest.raises(DatasetError, match="16-bit"):
        ScanNetDataset(root)[0]


def _folder(tmp_path: Path, frames: int = 2) -> Path:
    seq = SyntheticSequence(seed=4, frames=frames, width=64, height=48)
    root = tmp_path / "seq"
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    poses = []
    for i in range(frames):
        f = seq.render(i)
        Image.fromarray(f.color).save(root / "images" / f"{i:05d}.jpg")
        Image.fromarray(f.depth_mm).save(root / "depth" / f"{i:05d}.png")
        poses.append(f.pose.ravel())
    np.savetxt(root / "poses.txt", np.array(poses))
    np.savetxt(root / "K.txt", seq.intrinsics)
    return root


def test_folder_layout_refuses_bad_poses(tmp_path):
    root = _folder(tmp_path)
    assert len(FolderDataset(root)) == 2
    poses = np.loadtxt(root / "poses.txt")
    poses[1, 3] = np.nan
    np.savetxt(root / "poses.txt", poses)
    with pytest.raises(DatasetError, match=r"poses.txt:2: pose has non-finite"):
        FolderDataset(root)
    poses[1, 3] = 0.0
    poses[1, 0] = 3.0
    np.savetxt(root / "poses.txt", poses)
    with pytest.raises(DatasetError, match="not rigid"):
        FolderDataset(root)
    np.savetxt(root / "poses.txt", poses[:1])
    with pytest.raises(DatasetError, match="1 poses for 2 frames"):
        FolderDataset(root)


def test_empty_sequences_are_refused(tmp_path):
    root = _folder(tmp_path)
    for p in (root / "depth").iterdir():
        p.unlink()
    with pytest.raises(DatasetError, match="empty sequence"):
        FolderDataset(root)
    tum = tmp_path / "tum"
    tum.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        (tum / name).write_text("# nothing\n")
    with pytest.raises(DatasetError, match="empty sequence"):
        TUMDataset(tum)


def test_scannet_all_poses_invalid_is_an_empty_sequence(scannet_dir, tmp_path):
    src, _ = scannet_dir
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    for p in (root / "pose").iterdir():
        np.savetxt(p, np.full((4, 4), np.inf))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match="no frame has a valid pose"):
            ScanNetDataset(root)
