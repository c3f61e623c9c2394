"""ScanNet `.sens` files, written by the tests' own writer of the format, read back
through semlaps: frames, intrinsics, poses; invalid poses, odd sizes, truncation; and
`semlaps export-sens` into the export layout the ScanNet reader reads."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sens_files import write_sens

from semlaps.datasets import DatasetError, ScanNetDataset, SensDataset, open_dataset
from semlaps.synthetic import SyntheticSequence


@pytest.fixture(scope="module")
def sequence():
    return SyntheticSequence(seed=4, frames=6, width=90, height=70, sensor="kinect")  # odd sizes


@pytest.mark.parametrize("color,depth", [("png", "zlib"), ("raw", "raw"), ("jpeg", "zlib")])
def test_a_sens_file_reads_back_as_its_sequence(sequence, tmp_path, color, depth):
    path = tmp_path / "scene0000_00.sens"
    write_sens(path, sequence, color=color, depth=depth)
    ds = open_dataset(path)  # detected by the extension
    assert isinstance(ds, SensDataset) and len(ds) == 6 and ds.name == "scene0000_00"
    np.testing.assert_allclose(ds.intrinsics, sequence.intrinsics, rtol=1e-6)
    for i in range(6):
        a, b = ds[i], sequence[i]
        np.testing.assert_array_equal(a.depth, b.depth)  # depth is lossless
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)  # stored as float32
        if color == "jpeg":
            assert np.abs(a.color.astype(int) - b.color).mean() < 3.0
        else:
            np.testing.assert_array_equal(a.color, b.color)


def test_colour_larger_than_depth_is_resized_and_invalid_poses_are_skipped(sequence, tmp_path):
    path = tmp_path / "big.sens"
    write_sens(path, sequence, color="png", color_scale=2, invalid_pose_at=2)
    with pytest.warns(UserWarning, match="1 frame"):
        ds = SensDataset(path)
    assert len(ds) == 5 and [ds[i].index for i in range(5)] == [0, 1, 3, 4, 5]
    assert ds[0].color.shape == (70, 90, 3)
    assert np.abs(ds[0].color.astype(int) - sequence[0].color).mean() < 6.0


def test_a_truncated_sens_file_keeps_the_frames_before_the_cut(sequence, tmp_path):
    path = tmp_path / "cut.sens"
    write_sens(path, sequence, color="png")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 3 // 4])
    with pytest.warns(UserWarning, match="cut short after"):
        ds = SensDataset(path)
    assert 0 < len(ds) < 6
    np.testing.assert_array_equal(ds[len(ds) - 1].depth, sequence[len(ds) - 1].depth)
    junk = tmp_path / "junk.sens"
    junk.write_bytes(b"\x07\x00\x00\x00" + bytes(100))
    with pytest.raises(DatasetError, match="version 7"):
        SensDataset(junk)


def test_export_sens_writes_the_scannet_layout(sequence, tmp_path):
    path = tmp_path / "scene.sens"
    write_sens(path, sequence, color="jpeg", color_scale=2)
    out = tmp_path / "export"
    cmd = [sys.executable, "-m", "semlaps.cli", "export-sens", str(path), str(out), "--every", "2", "--resize-color"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["0.png", "2.png", "4.png"]
    ds = ScanNetDataset(out)
    assert len(ds) == 3
    np.testing.assert_allclose(ds.intrinsics, sequence.intrinsics, rtol=1e-6)
    for j, i in enumerate((0, 2, 4)):
        f = ds[j]
        assert f.index == i and f.color.shape == (70, 90, 3)
        np.testing.assert_array_equal(f.depth, sequence[i].depth)
        np.testing.assert_allclose(f.pose, sequence[i].pose, atol=1e-6)
