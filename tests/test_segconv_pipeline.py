"""SegConvNet in the pipeline: training data from mapped scenes (make-segments), a few
training steps and an export through the CLI, and refined labels in a run's outputs."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training SegConvNet needs the train extra (torch)")

from semlaps.segments import FEATURES  # noqa: E402

SPEC = "synthetic:seed={seed},frames=30,width=160,height=120,sensor=kinect"


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "semlaps.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def segments(tmp_path_factory):
    out = tmp_path_factory.mktemp("segments")
    args = ["--k", "16", "--key-every", "5", "--oracle-labels"]
    r = _cli("make-segments", SPEC.format(seed="1..2"), "--out", str(out), "--jobs", "2", *args)
    assert r.returncode == 0, r.stderr
    return out


def test_make_segments_labels_segments_with_their_majority_class(segments):
    from semlaps.train.segments import load_scene

    assert sorted(f.name for f in segments.glob("*.done")) == ["synthetic-0001.done", "synthetic-0002.done"]
    # Snapshots after a quarter, half, three quarters and all of the 30 frames (those
    # with at least K = 16 segments).
    files = sorted(segments.glob("synthetic-0001-f*.npz"))
    assert [f.name for f in files][-2:] == ["synthetic-0001-f00022.npz", "synthetic-0001-f00030.npz"]
    sizes = [len(load_scene(f)["labels"]) for f in files]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1]  # the map grows
    s = load_scene(files[-1])
    n = len(s["labels"])
    assert s["features"].shape == (n, FEATURES) and s["neighbours"].shape == (n, 16)
    # Each segment's label is the most frequent true class among its voxels.
    for i in np.random.default_rng(0).choice(n, 20, replace=False):
        votes = np.bincount(s["voxel_truth"][s["voxel_segment"] == i], minlength=21)
        votes[0] = 0
        assert s["labels"][i] == (votes.argmax() if votes.max() else 0)
    assert (s["labels"] > 0).mean() > 0.9
    # With oracle labels fused, the voxels' fused classes mostly are the true ones.
    labelled = s["voxel_truth"] > 0
    assert (s["voxel_fused"][labelled] == s["voxel_truth"][labelled]).mean() > 0.8
    # Resumable: a second run skips the scenes already written.
    r = _cli("make-segments", SPEC.format(seed="1..2"), "--out", str(segments), "--k", "16", "--oracle-labels")
    assert r.returncode == 0 and r.stdout.count("done before") == 2, r.stdout


def test_train_segconv_lowers_the_loss_and_exports_a_model_the_runtime_loads(segments, tmp_path):
    import json

    from semlaps.runtime.segconv import SegConvRuntime
    from semlaps.train.segconv import load_scenes

    run = tmp_path / "run"
    r = _cli("train-segconv", "--train", str(segments), "--val", str(segments), "--out", str(run), "--k", "16",
             "--epochs", "40", "--batch-size", "2", "--lr", "5e-3")  # fmt: skip
    assert r.returncode == 0, r.stderr
    history = json.loads((run / "history.json").read_text())
    assert len(history) == 40
    assert history[-1]["loss"] < 0.7 * history[0]["loss"]
    # Validation here is the training data: the network fits it beyond fusion alone.
    assert history[-1]["val"]["miou"] > history[-1]["val"]["fused_miou"] + 0.01
    r = _cli("export-segconv", str(run / "best.pt"), "--out", str(tmp_path / "m.onnx"))
    assert r.returncode == 0, r.stderr
    rt = SegConvRuntime(tmp_path / "m.onnx")
    scene = load_scenes([segments], 16)[0]
    probs = rt({k: scene[k] for k in ("features", "centres", "normals", "covariances", "neighbours")})
    assert probs.shape == (len(scene["labels"]), 21)
    # Resuming with another K is refused with the reason.
    r = _cli("train-segconv", "--train", str(segments), "--out", str(run), "--k", "8", "--resume")
    assert r.returncode != 0 and "K" in r.stderr.splitlines()[-1]
    for option in ("--channels", "--kernel-weights"):
        r = _cli("train-segconv", "--train", str(segments), "--out", str(tmp_path / "bad"), option, "0")
        assert r.returncode != 0 and option in r.stderr.splitlines()[-1]
    r = _cli("train-segconv", "--train", str(segments), "--out", str(tmp_path / "bad"), "--correction-bound", "0")
    assert r.returncode == 1 and "--correction-bound must be positive" in r.stderr.splitlines()[-1]


def test_a_run_with_segconv_writes_refined_labels_and_eval_scores_them(tmp_path):
    import json

    from semlaps.classes import CLASS_NAMES
    from semlaps.models.segconv import SegConvNet, export_onnx
    from semlaps.synthetic import SyntheticSequence

    # A network that calls every segment a floor: its answer is known exactly.
    floor = CLASS_NAMES.index("floor")
    net = SegConvNet().eval()
    with torch.no_grad():
        net.prior_gate.zero_()
        net.classifier.weight.zero_()
        net.classifier.bias.zero_()
        net.classifier.bias[floor] = 10.0
    export_onnx(net, tmp_path / "floor.onnx", k=16)
    out = tmp_path / "runs"
    r = _cli("run", SPEC.format(seed=5), "--out", str(out), "--oracle-labels", "--key-every", "5",
             "--set", f"segconv_model={tmp_path / 'floor.onnx'}")  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "latest" / "summary.json").read_text())
    assert summary["refined"] is True and "key:segconv" in summary["timing"]
    with np.load(out / "latest" / "segments.npz") as z:
        assert len(z["refined_centers"]) == len(z["refined_labels"]) > 1000
        assert len(z["segment_ids"]) == summary["segments"]
        assert (z["segment_labels"] == floor).all()
    gt = tmp_path / "gt.ply"
    SyntheticSequence(seed=5).scene.write_gt_mesh(gt)
    scored = {}
    for flag in ([], ["--fused"]):
        r = _cli("eval", str(out / "latest"), str(gt), "--observed-only", "--json", *flag)
        assert r.returncode == 0, r.stderr
        scored[json.loads(r.stdout)["labels"]] = json.loads(r.stdout)
    # Fused oracle labels score high; "all floor" gets the floor right and little else
    # (vertices near no segmented voxel keep fusion's label: 3.5 % of the wall here).
    assert scored["fusion"]["miou"] > 0.9
    refined = scored["segconv"]["per_class"]
    assert refined["floor"]["acc"] > 0.95 and refined["wall"]["iou"] < 0.1
    # The labelled mesh carries the refined labels too.
    from semlaps.segmentation import read_mesh

    labels = read_mesh(out / "latest" / "mesh.ply")["labels"]
    assert (labels == floor).mean() > 0.95


def test_train_segconv_under_torchrun_with_two_processes(segments, tmp_path):
    import json
    import os

    from semlaps.train.segconv import load_segconv

    scenes = len(list(segments.glob("*.npz")))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "semlaps.cli"]
    cmd += ["train-segconv", "--train", str(segments), "--out", str(tmp_path), "--k", "16", "--epochs", "1"]
    r = subprocess.run([*cmd, "--batch-size", "2"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # One scene per process and step: the scenes are split between the two.
    history = json.loads((tmp_path / "history.json").read_text())
    assert history[0]["step"] == -(-scenes // 2)
    model, k = load_segconv(tmp_path / "last.pt")
    assert k == 16 and np.isfinite(history[0]["loss"])


def test_make_segments_mesh_recipe_segments_the_ground_truth_mesh(tmp_path):
    from semlaps import _core
    from semlaps.classes import nyu40_to_scannet20
    from semlaps.train.segments import load_scene

    r = _cli("make-segments", SPEC.format(seed=3), "--out", str(tmp_path), "--recipe", "mesh", "--k", "16",
             "--oracle-labels", "--key-every", "5")  # fmt: skip
    assert r.returncode == 0, r.stderr
    s = load_scene(tmp_path / "synthetic-0003-f00030.npz")
    gt = _core.SyntheticScene(3).gt_mesh()
    # One entry per ground-truth vertex; every segment labelled by its vertices' majority.
    assert len(s["voxel_segment"]) == len(gt["vertices"])
    np.testing.assert_array_equal(s["voxel_truth"], nyu40_to_scannet20(gt["labels"]))
    votes = np.zeros((len(s["labels"]), 21), np.int64)
    np.add.at(votes, (s["voxel_segment"], s["voxel_truth"]), 1)
    votes[:, 0] = 0
    np.testing.assert_array_equal(s["labels"], np.where(votes.max(1) > 0, votes.argmax(1), 0))
    # Vertices the walk saw carry the fused (oracle) labels.
    seen = s["voxel_fused"] > 0
    assert 0.02 < seen.mean() < 0.9
    assert (s["voxel_fused"][seen] == s["voxel_truth"][seen]).mean() > 0.8
