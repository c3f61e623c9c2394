"""The command line, run as a user would."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np

from semlaps import _core
from semlaps.datasets import open_dataset


def semlaps(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "semlaps.cli", *args], capture_output=True, text=True, timeout=300)


def test_help_lists_the_commands():
    r = semlaps("--help")
    assert r.returncode == 0
    assert "demo" in r.stdout and "synth" in r.stdout
    r = semlaps("synth", "--help")
    assert r.returncode == 0 and "--seed" in r.stdout and "ScanNet" in r.stdout


def test_synth_writes_a_readable_scannet_sequence(tmp_path):
    out = tmp_path / "scene"
    r = semlaps("synth", "--seed", "3", "--frames", "4", "--width", "96", "--height", "72", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "wrote 4 frames" in r.stdout
    ds = open_dataset(out)
    assert len(ds) == 4
    assert (ds[3].depth > 0).mean() > 0.8
    assert any(out.glob("*_vh_clean_2.labels.ply"))
    assert np.isfinite(ds[0].pose).all()


def test_unwritable_output_is_one_clear_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = semlaps("synth", "--frames", "2", "--out", str(blocker / "sub"))
    assert r.returncode == 1
    assert r.stderr.startswith("semlaps: error: cannot create output folder")
    assert "Traceback" not in r.stderr
    r = semlaps("synth", "--frames", "0", "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and "at least one frame" in r.stderr


def test_demo_maps_the_scene_with_oracle_labels(tmp_path):
    out = tmp_path / "demo"
    r = semlaps("demo", "--frames", "20", "--oracle-labels", "--key-every", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    m = re.search(r"Bayesian fusion: +mIoU ([0-9.]+)", r.stdout)
    assert "(oracle labels)" in r.stdout and m and float(m.group(1)) > 90.0, r.stdout  # 96.6 over 60 frames
    assert (out / "meta.json").is_file()
    for name in ("mesh.ply", "mesh_rgb.ply", "mesh.png", "map.semlaps", "timing.csv", "segments.npz"):
        assert (out / "runs" / "latest" / name).is_file(), name
    vmap = _core.VoxelMap.load(out / "runs" / "latest" / "map.semlaps")
    assert vmap.frame_count == 20


def test_demo_maps_the_scene_with_the_shipped_lpn(tmp_path):
    out = tmp_path / "demo"
    r = semlaps("demo", "--out", str(out))  # the default 60 frames
    assert r.returncode == 0, r.stderr
    assert "(lpn-small-rgbd, 3 views)" in r.stdout, r.stdout
    fused = float(re.search(r"Bayesian fusion: +mIoU ([0-9.]+)", r.stdout).group(1))
    refined = float(re.search(r"\+ SegConvNet: +mIoU ([0-9.]+)", r.stdout).group(1))
    # Measured: 63.4 fused, 78.4 refined (earlier, over only 20 frames, 7 % of the room: 73.6 -> 75.2).
    assert fused > 55.0 and refined > fused + 5.0, r.stdout
    for stage in ("qpos", "segconv", "Hz median"):
        assert stage in r.stdout


def test_oseg_segments_a_labelled_ply_and_scores_it(tmp_path):
    import json

    mesh = tmp_path / "room_vh_clean_2.labels.ply"
    _core.SyntheticScene(4, "bedroom", False).write_gt_mesh(mesh, max_edge=0.05)
    r = semlaps("oseg", str(mesh), "--size", "60")
    assert r.returncode == 0, r.stderr
    segs = json.loads((tmp_path / "room_vh_clean_2.qpos.segs.json").read_text())
    n_vertices = _core.SyntheticScene(4, "bedroom", False).gt_mesh(0.05)["vertices"].shape[0]
    assert len(segs["segIndices"]) == n_vertices
    ose = float(re.search(r"OSE ([0-9.]+) %", r.stdout).group(1))
    assert ose < 1.0, r.stdout
    # The mesh has vertex colours: QPOS weighs them unless told not to.
    assert segs["params"]["colors"] is True
    r = semlaps("oseg", str(mesh), "--no-color", "--out", str(tmp_path / "plain.json"))
    assert r.returncode == 0, r.stderr
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert plain["params"]["colors"] is False and plain["segIndices"] != segs["segIndices"]
    gt = _core.SyntheticScene(4, "bedroom", False).gt_mesh(0.05)
    assert plain["segIndices"] == _core.qpos_mesh(gt["vertices"], gt["faces"]).tolist()
    r = semlaps("oseg", str(mesh), "--method", "supervoxel")
    assert r.returncode == 0, r.stderr
    sv = json.loads((tmp_path / "room_vh_clean_2.supervoxel.segs.json").read_text())
    assert max(sv["segIndices"]) + 1 == round(n_vertices / 60)
    r = semlaps("oseg", str(tmp_path / "missing.ply"))
    assert r.returncode == 1 and "file not found" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "bad.ply").write_text("not a ply")
    r = semlaps("oseg", str(tmp_path / "bad.ply"))
    assert r.returncode == 1 and "not a readable triangle mesh" in r.stderr


def test_mesh_colours_of_other_types_are_read_as_8_bit(tmp_path):
    from plyfile import PlyData, PlyElement

    from semlaps.segmentation import read_mesh

    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    for dtype, values, want in (
        ("f4", [0.0, 0.5, 1.0], [0, 128, 255]),  # 0-1 floats
        ("f4", [0.0, 127.6, 300.0], [0, 128, 255]),  # 0-255 floats, one beyond
        ("u2", [0, 200, 1000], [0, 200, 255]),  # wide integers clipped, not wrapped
    ):
        vertex = np.array(
            [(float(i), 0.0, 0.0, values[i], values[i], values[i]) for i in range(3)],
            dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", dtype), ("green", dtype), ("blue", dtype)],
        )
        path = tmp_path / f"{dtype}-{values[2]}.ply"
        PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(faces, "face")]).write(str(path))
        colors = read_mesh(path)["colors"]
        assert colors.dtype == np.uint8 and colors[:, 0].tolist() == want, (dtype, colors)
