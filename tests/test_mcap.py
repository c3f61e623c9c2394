"""MCAP (ROS 2) input: logs written with the mcap / mcap-ros2-support writers from a
synthetic sequence read back as the same frames, intrinsics and poses; topic choice,
pairing, encodings, truncated and corrupted files; and a run on a log."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mcap_ros2", reason="writing test logs needs mcap-ros2-support (test extra)")

from mcap_logs import write_ros2_log  # noqa: E402

from semlaps.datasets import DatasetError, McapDataset, open_dataset  # noqa: E402
from semlaps.synthetic import SyntheticSequence  # noqa: E402


@pytest.fixture(scope="module")
def sequence():
    return SyntheticSequence(seed=2, frames=12, width=96, height=72, sensor="kinect")


@pytest.fixture(scope="module")
def log(sequence, tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    write_ros2_log(path, sequence)
    return path


def _same_frames(ds, sequence, pose_tol=1e-9):
    assert len(ds) == len(sequence)
    np.testing.assert_array_equal(ds.intrinsics, sequence.intrinsics)
    for i in range(len(sequence)):
        a, b = ds[i], sequence[i]
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.pose, b.pose, atol=pose_tol, rtol=0)


def test_a_ros2_log_reads_back_as_the_source_sequence(log, sequence):
    ds = open_dataset(log)  # detected by the extension
    assert isinstance(ds, McapDataset)
    assert ds.log.color_topic == "/camera/color/image_raw" and ds.log.depth_topic == "/camera/depth/image_rect_raw"
    # Poses: world -> base_link (moving, /tf) composed with the static camera mount.
    _same_frames(ds, sequence)
    # Going back re-reads the stream.
    np.testing.assert_array_equal(ds[2].color, sequence[2].color)
    assert ds.stamps[1] - ds.stamps[0] == round(1e9 / 30)


@pytest.mark.parametrize(
    "kw",
    [
        {"color_encoding": "bgr8", "depth_encoding": "32FC1", "compression": "lz4"},
        {"color_encoding": "rgba8", "row_padding": 7, "compression": "none"},
        {"pose_topic": "pose"},
        {"pose_topic": "odometry"},
    ],
)
def test_encodings_padding_compression_and_pose_topics(sequence, tmp_path, kw):
    path = tmp_path / "log.mcap"
    write_ros2_log(path, sequence, **kw)
    _same_frames(McapDataset(path), sequence, pose_tol=1e-6)


@pytest.mark.parametrize("codec", ["png", "rvl"])
def test_compressed_depth_16uc1_and_32fc1_as_png_and_rvl(sequence, tmp_path, codec):
    from mcap_logs import quantised_depth

    path = tmp_path / "mm.mcap"
    write_ros2_log(path, sequence, depth_encoding=f"compressedDepth {codec}")
    _same_frames(McapDataset(path), sequence)  # millimetres, lossless: bit-exact
    path = tmp_path / "inverse.mcap"
    write_ros2_log(path, sequence, depth_encoding=f"compressedDepth 32FC1 {codec}")
    ds = McapDataset(path)
    for i in (0, len(ds) - 1):
        expected = quantised_depth(sequence[i].depth)
        np.testing.assert_allclose(ds[i].depth, expected, rtol=1e-6)
        valid = sequence[i].depth > 0
        assert (ds[i].depth[~valid] == 0).all() and valid.mean() > 0.5
        # The quantisation itself: a few mm at a few metres.
        assert np.abs(ds[i].depth[valid] - sequence[i].depth[valid]).max() < 0.03


def test_compressed_colour_and_depth(sequence, tmp_path):
    import io

    from mcap_logs import _jpeg
    from PIL import Image

    path = tmp_path / "png.mcap"
    write_ros2_log(path, sequence, color_encoding="png", depth_encoding="compressedDepth")
    ds = McapDataset(path)
    assert ds.log.color_topic.endswith("/compressed") and ds.log.depth_topic.endswith("/compressedDepth")
    _same_frames(ds, sequence)  # PNG is lossless: bit-exact
    path = tmp_path / "jpeg.mcap"
    write_ros2_log(path, sequence, color_encoding="jpeg")
    ds = McapDataset(path)
    for i in (0, 5):
        # JPEG is lossy: the frame is what another decoder (Pillow's libjpeg) makes of it.
        ours = ds[i].color.astype(int)
        theirs = np.asarray(Image.open(io.BytesIO(_jpeg(sequence[i].color))).convert("RGB")).astype(int)
        assert np.abs(ours - theirs).max() <= 4 and np.abs(ours - theirs).mean() < 0.5
        np.testing.assert_array_equal(ds[i].depth, sequence[i].depth)


@pytest.mark.parametrize("compressed", [False, True])
def test_a_foxglove_protobuf_log_reads_back_as_the_source_sequence(sequence, tmp_path, compressed):
    pytest.importorskip("foxglove_schemas_protobuf", reason="needs foxglove-schemas-protobuf (test extra)")
    from mcap_logs import write_foxglove_log

    path = tmp_path / "foxglove.mcap"
    write_foxglove_log(path, sequence, compressed)
    _same_frames(McapDataset(path), sequence)


def test_a_rosbag2_folder_is_detected(log, tmp_path):
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "bag_0.mcap").write_bytes(log.read_bytes())
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    assert len(open_dataset(folder)) == 12


def test_truncated_log_gives_the_frames_before_the_cut_with_a_warning(sequence, tmp_path):
    log = tmp_path / "small-chunks.mcap"
    write_ros2_log(log, sequence, chunk_size=16_000)  # a crash loses only the last chunk
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.warns(UserWarning, match="truncated"):
        ds = McapDataset(cut)
    assert 0 < len(ds) < 12
    np.testing.assert_array_equal(ds[len(ds) - 1].depth, sequence[len(ds) - 1].depth)


def test_corrupted_and_wrong_logs_give_clear_errors(log, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 10)
    with pytest.raises(DatasetError, match="junk.mcap: stopped reading"):
        McapDataset(junk)
    with pytest.raises(DatasetError, match="no topic /nope; topics:\n  /camera/color/camera_info"):
        McapDataset(log, color_topic="/nope")
    # Every topic with its schema and message count (also listed in that error).
    topics = {t: (s, n) for t, s, n in McapDataset(log).log.topics}
    assert topics["/camera/depth/image_rect_raw"] == ("sensor_msgs/msg/Image", len(McapDataset(log)))
    assert topics["/tf_static"][0] == "tf2_msgs/msg/TFMessage"
    # A depth topic asked for as colour: the frame says which encoding it cannot use.
    with pytest.raises(DatasetError, match="unsupported colour encoding 16UC1"):
        McapDataset(log, color_topic="/camera/depth/image_rect_raw")[0]
    # A well-formed log whose depth message is malformed CDR: named by topic and time.
    from mcap_logs import T0, write_raw_messages

    bad = tmp_path / "bad-cdr.mcap"
    write_raw_messages(bad, [("/camera/depth/image_raw", "sensor_msgs/msg/Image", b"\x00\x01\x00\x00\x05")])
    with pytest.raises(DatasetError, match=f"/camera/depth/image_raw at log time {T0} ns: message ends inside"):
        McapDataset(bad)


def test_run_on_a_log_makes_the_same_map_as_the_sequence(log, tmp_path):
    from semlaps import _core

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "semlaps.cli", "run", *args], capture_output=True, text=True)

    maps = []
    spec = "synthetic:seed=2,frames=12,width=96,height=72,sensor=kinect"
    for data, extra in ((str(log), ["--color-topic", "/camera/color/image_raw"]), (spec, [])):
        out = tmp_path / str(len(maps))
        r = run(data, "--key-every", "3", "--out", str(out), *extra)
        assert r.returncode == 0, r.stderr
        maps.append(_core.VoxelMap.load(out / "latest" / "map.semlaps").surface())
    r = run(spec, "--pose-topic", "/odom", "--out", str(tmp_path))
    assert r.returncode == 1 and "--pose-topic applies to MCAP logs only" in r.stderr
    for name in ("voxels", "labels", "colors"):
        np.testing.assert_array_equal(maps[0][name], maps[1][name])
    np.testing.assert_allclose(maps[0]["probs"], maps[1]["probs"], atol=1e-6)
