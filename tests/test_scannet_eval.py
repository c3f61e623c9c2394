"""`semlaps eval-scannet` on a tiny ScanNet-like tree: one scene in the export layout,
one as a .sens file, each with its labelled mesh; totals, per-scene results, resume."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from sens_files import write_sens

from semlaps.evaluation import scores
from semlaps.synthetic import SyntheticSequence


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "semlaps.cli", *args], capture_output=True, text=True)


def test_eval_scannet_scores_a_split_and_resumes(tmp_path):
    scans = tmp_path / "scans"
    a = SyntheticSequence(seed=1, frames=20, width=160, height=120, sensor="kinect")
    a.write_scannet(scans / "scene0000_00")
    b = SyntheticSequence(seed=2, frames=20, width=160, height=120, sensor="kinect")
    (scans / "scene0001_00").mkdir(parents=True)
    write_sens(scans / "scene0001_00" / "scene0001_00.sens", b, color="png")
    b.scene.write_gt_mesh(scans / "scene0001_00" / "scene0001_00_vh_clean_2.labels.ply")
    split = tmp_path / "val.txt"
    split.write_text("scene0000_00\nscene0001_00\n")
    out = tmp_path / "eval"
    args = ["eval-scannet", "--scans", str(scans), "--split", str(split), "--out", str(out), "--key-every", "5"]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    for row in ("3D fusion", "3D SegCon", "2D LPN"):
        assert row in r.stdout
    report = json.loads((out / "results.json").read_text())
    assert report["scenes"] == 2 and 0 < report["fusion"]["miou"] < 1 and 0 < report["segconv"]["miou"] < 1
    # The totals are the summed per-scene matrices.
    files = [np.load(out / "scenes" / f"{n}.npz") for n in ("scene0000_00", "scene0001_00")]
    assert abs(scores(files[0]["fusion"] + files[1]["fusion"]).miou - report["fusion"]["miou"]) < 1e-12
    # 2D is scored on the labelled key-frames only: the .sens scene has no labels.
    assert files[1]["2d"].sum() == 0 and files[0]["2d"].sum() > 0
    # A scene's score is what semlaps run + semlaps eval give for it, with key-frames at the
    # same fixed spacing (eval-scannet adds none on fast motion).
    runs = tmp_path / "runs"
    fixed = ["--key-every", "5", "--set", "key_move_m=0", "--set", "key_turn_deg=0"]
    assert _cli("run", str(scans / "scene0000_00"), *fixed, "--out", str(runs)).returncode == 0
    gt = next((scans / "scene0000_00").glob("*_vh_clean_2.labels.ply"))
    single = json.loads(_cli("eval", str(runs / "latest"), str(gt), "--fused", "--json").stdout)
    assert abs(single["miou"] - scores(files[0]["fusion"]).miou) < 1e-9
    # Resume (through the process pool): both scenes are done already.
    r = _cli(*args, "--jobs", "2")
    assert r.returncode == 0 and r.stdout.count("done before") == 2
    assert _cli("eval-scannet", "--scans", str(tmp_path), "--split", str(split)).returncode == 1
