"""What a ScanNet user runs, on a synthetic ScanNet-like tree (`semlaps synth-scannet`):
the raw scene folders read back exactly, the `--config scannet` recipe sets the paper's
options (the command line still wins), every stage runs end to end from the split lists,
and per-scene work runs on a local Ray instance with 2 workers, a failing scene losing
nothing else."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from semlaps.classes import nyu40_to_scannet20
from semlaps.datasets import SensDataset, open_dataset
from semlaps.synthetic import SyntheticSequence

FRAMES = 44  # enough for 3 views 10 frames apart


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "semlaps.cli", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scannet")
    r = _cli("synth-scannet", "--out", str(root), "--train", "0", "--val", "1", "--frames", str(FRAMES))
    assert r.returncode == 0, r.stderr
    return root


def test_the_tree_reads_back_as_written(tmp_path, tree):
    assert (tree / "scannetv2_train.txt").read_text().split() == ["scene0000_00"]
    assert (tree / "scannetv2_val.txt").read_text().split() == ["scene0001_00"]
    scene = tree / "scans" / "scene0001_00"
    dataset = open_dataset(scene)  # the raw scene folder is detected
    assert isinstance(dataset, SensDataset) and len(dataset) == FRAMES
    truth = SyntheticSequence(seed=1, frames=FRAMES, width=160, height=120, sensor="kinect")
    for i in (0, 1, 2, 17, FRAMES - 1):  # in order (read ahead in parallel) and then a jump back
        frame, rendered = dataset[i], truth.render(i)
        assert np.array_equal(frame.depth, rendered.depth_mm.astype(np.float32) / 1000.0)
        assert np.allclose(frame.pose, rendered.pose, atol=1e-6)
        # Raw ids through the tsv give the generator's classes back.
        assert np.array_equal(frame.labels, nyu40_to_scannet20(rendered.nyu40))
        assert np.abs(frame.color.astype(int) - rendered.color.astype(int)).mean() < 6  # JPEG at twice the size
    assert np.array_equal(dataset[3].depth, truth.render(3).depth_mm.astype(np.float32) / 1000.0)
    # The label archive unzipped to label-filt/ (as some copies of ScanNet hold it) reads the same.
    unzipped = tmp_path / "scans" / scene.name
    unzipped.mkdir(parents=True)
    (unzipped / f"{scene.name}.sens").symlink_to(scene / f"{scene.name}.sens")
    with zipfile.ZipFile(scene / f"{scene.name}_2d-label-filt.zip") as z:
        z.extractall(unzipped)
    again = SensDataset(unzipped, label_map=tree / "scannetv2-labels.combined.tsv")
    assert (unzipped / "label-filt").is_dir() and np.array_equal(again[17].labels, dataset[17].labels)
    # Without the label map the raw ids mean nothing: a clear error, not wrong classes.
    (tree / "scannetv2-labels.combined.tsv").rename(tree / "moved.tsv")
    try:
        r = _cli("run", str(scene), "--out", str(tree / "runs"))
        assert r.returncode == 1 and "label map" in r.stderr and "Traceback" not in r.stderr
    finally:
        (tree / "moved.tsv").rename(tree / "scannetv2-labels.combined.tsv")


def test_recipe_errors_are_one_line(tmp_path, tree):
    bad = tmp_path / "bad.yaml"
    bad.write_text("commands:\n  eval-scannet:\n    no_such_option: 1\n")
    args = ["--scans", str(tree / "scans"), "--split", str(tree / "scannetv2_val.txt"), "--out", str(tmp_path)]
    r = _cli("eval-scannet", *args, "--config", str(bad))
    assert r.returncode == 1 and "no_such_option" in r.stderr and "Traceback" not in r.stderr
    plain = tmp_path / "mapper.yaml"
    plain.write_text("key_every: 5\n")
    r = _cli("train-segconv", "--train", str(tmp_path), "--out", str(tmp_path), "--config", str(plain))
    assert r.returncode == 1 and "takes a recipe" in r.stderr
    r = _cli("eval-scannet", *args, "--config", "no-such-recipe")
    assert r.returncode == 1 and "scannet" in r.stderr  # lists the packaged recipes
    # Values of the wrong kind are refused as the command line would refuse them (argparse
    # itself converts only the defaults that are strings).
    wrong = [
        ("train-segconv:\n    k: 2.5", "--k: invalid value 2.5"),
        ("train-segconv:\n    no_augment: maybe", "--no-augment is a switch: true or false"),
        ("make-segments:\n    recipe: nonsense", "--recipe must be one of pipeline, mesh"),
    ]
    for section, message in wrong:
        bad.write_text(f"commands:\n  {section}\n")
        command = section.split(":")[0]
        more = ["--train", str(tmp_path)] if command == "train-segconv" else [str(tree / "scans")]
        r = _cli(command, *more, "--out", str(tmp_path), "--config", str(bad))
        assert r.returncode == 1 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_recipe_runs_every_stage_from_the_split_lists(tmp_path, tree):
    torch = pytest.importorskip("torch", reason="training needs the train extra")
    train_split, val_split = str(tree / "scannetv2_train.txt"), str(tree / "scannetv2_val.txt")
    split_args = ["--scans", str(tree / "scans")]
    r = _cli("train-lpn", "--config", "scannet", *split_args, "--train-split", train_split, "--val-split", val_split,
             "--out", str(tmp_path / "lpn"), "--size", "96x128", "--backbone", "small", "--step", "10",
             "--batch-size", "2", "--epochs", "1", "--max-steps", "2")  # fmt: skip
    assert r.returncode == 0, r.stderr
    options = torch.load(tmp_path / "lpn" / "last.pt", weights_only=False)["options"]
    # The paper's settings from the recipe, the command line's where given.
    assert (options["lr"], options["views"], options["window"], options["aux"]) == (1e-4, 3, 80, 0.2)
    assert (options["step"], options["batch_size"], options["model"]["backbone"]) == (10, 2, "small")
    r = _cli("export-lpn", str(tmp_path / "lpn" / "last.pt"), "--out", str(tmp_path / "lpn.onnx"), "--size", "96x128")
    assert r.returncode == 0, r.stderr

    # Validation by the recipe (QPOS on the scene's mesh); training from the live map's
    # segments (--recipe pipeline, which also shows the command line winning; and quicker).
    for split, path, more in (("train", train_split, ["--recipe", "pipeline"]), ("val", val_split, [])):
        r = _cli("make-segments", "--config", "scannet", *split_args, "--split", path, *more,
                 "--out", str(tmp_path / "seg" / split), "--model", str(tmp_path / "lpn.onnx"))  # fmt: skip
        assert r.returncode == 0, r.stderr
    files = sorted((tmp_path / "seg" / "train").glob("*.npz"))
    # The recipe: one snapshot per scene, K = 64 neighbours.
    assert [f.name for f in files] == [f"scene0000_00-f000{FRAMES}.npz"]
    with np.load(files[0]) as z:
        assert z["neighbours"].shape[1] == 64

    r = _cli("train-segconv", "--config", "scannet", "--train", str(tmp_path / "seg" / "train"),
             "--val", str(tmp_path / "seg" / "val"), "--out", str(tmp_path / "scn"), "--epochs", "1")  # fmt: skip
    assert r.returncode == 0, r.stderr
    options = torch.load(tmp_path / "scn" / "last.pt", weights_only=False)["options"]
    assert (options["lr"], options["k"], options["batch_size"], options["epochs"]) == (5e-4, 64, 12, 1)
    r = _cli("export-segconv", str(tmp_path / "scn" / "last.pt"), "--out", str(tmp_path / "scn.onnx"))
    assert r.returncode == 0, r.stderr

    out = tmp_path / "eval"
    r = _cli("eval-scannet", "--config", "scannet", *split_args, "--split", val_split, "--out", str(out),
             "--model", str(tmp_path / "lpn.onnx"), "--set", f"segconv_model={tmp_path / 'scn.onnx'}")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "3D fusion" in r.stdout and "3D SegCon" in r.stdout and "2D LPN" in r.stdout
    report = json.loads((out / "results.json").read_text())
    assert report["scenes"] == 1 and {"fusion", "segconv", "2d"} <= set(report)
    # 2D is scored on the labelled pixels of the key-frames, every 20th frame by the recipe.
    val = SensDataset(tree / "scans" / "scene0001_00")
    with np.load(out / "scenes" / "scene0001_00.npz") as z:
        assert z["2d"].sum() == sum(int((val[i].labels > 0).sum()) for i in (0, 20, 40))


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is an optional extra (semlaps[ray])")
def test_ray_runs_scenes_on_two_workers_and_a_failure_loses_nothing(tmp_path, tree):
    scans = tmp_path / "scans"
    for name in ("scene0000_00", "scene0001_00"):
        (scans / name).mkdir(parents=True)
        for f in (tree / "scans" / name).iterdir():
            (scans / name / f.name).symlink_to(f)
    (tmp_path / "scannetv2-labels.combined.tsv").symlink_to(tree / "scannetv2-labels.combined.tsv")
    (scans / "scene0099_00").mkdir()
    (scans / "scene0099_00" / "scene0099_00.sens").write_bytes(b"not a sensor stream")
    split = tmp_path / "split.txt"
    split.write_text("scene0000_00\nscene0099_00\nscene0001_00\n")
    out = tmp_path / "seg"
    args = ["make-segments", "--scans", str(scans), "--split", str(split), "--out", str(out), "--k", "16"]
    r = _cli(*args, "--ray", "local", "--jobs", "2", "--key-every", "10")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "1 of 3 scene(s) failed" in r.stderr and "scene0099_00" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in out.glob("*.done")) == ["scene0000_00.done", "scene0001_00.done"]
