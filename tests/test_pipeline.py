"""`semlaps run` and `semlaps eval` end to end, as a user runs them (subprocesses)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from semlaps import _core
from semlaps.synthetic import SyntheticSequence

SPEC = "synthetic:seed=5,frames={frames},width=160,height=120,sensor=kinect"


def semlaps(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "semlaps.cli", *args], capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def gt_mesh(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gt") / "scene_vh_clean_2.labels.ply"
    SyntheticSequence(seed=5, frames=1).scene.write_gt_mesh(path)
    return path


def test_run_with_oracle_labels_then_eval(tmp_path, gt_mesh):
    out = tmp_path / "runs"
    r = semlaps("run", SPEC.format(frames=40), "--oracle-labels", "--key-every", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    run = out / "latest"
    for name in ("mesh.ply", "mesh_rgb.ply", "map.semlaps", "segments.npz", "timing.csv", "config.yaml"):
        assert (run / name).is_file(), name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["frames"] == 40 and summary["key_frames"] == 20
    assert summary["up"] == "z"  # the synthetic rooms' vertical, found from the camera poses
    assert summary["segments"] > 10
    assert "integrate" in r.stdout and "Hz" in r.stdout and "re-run by SegConvNet" in r.stdout
    assert summary["work"]["segments"] > 10 and "segconv_rows" in (run / "timing.csv").read_text().splitlines()[0]
    assert "oracle_labels: true" in (run / "config.yaml").read_text()
    seg = np.load(run / "segments.npz")
    assert len(seg["voxels"]) == len(seg["segments"]) > 0
    e = semlaps("eval", str(run), str(gt_mesh), "--observed-only", "--json")
    assert e.returncode == 0, e.stderr
    scores = json.loads(e.stdout)
    assert scores["miou"] >= 0.9, scores  # oracle labels: the mapping itself loses little
    assert 0 < scores["coverage"] < 1 and "wall" in scores["per_class"]
    # Scored over the whole mesh, what the short walk never saw counts against it.
    full = json.loads(semlaps("eval", str(run), str(gt_mesh), "--json").stdout)
    assert full["miou"] < scores["miou"]
    assert _core.VoxelMap.load(run / "map.semlaps").frame_count == 40


def test_run_reads_settings_from_yaml_and_refuses_unknown_ones(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("key_every: 5\nqpos: false\n")
    out = tmp_path / "runs"
    r = semlaps("run", SPEC.format(frames=10), "--oracle-labels", "--config", str(cfg), "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "latest" / "summary.json").read_text())
    assert summary["key_frames"] == 2 and summary["segments"] is None
    cfg.write_text("key_evry: 5\n")
    r = semlaps("run", SPEC.format(frames=10), "--config", str(cfg), "--out", str(out))
    assert r.returncode == 1 and "unknown setting(s) key_evry" in r.stderr and "Traceback" not in r.stderr
    cfg.write_text("qpos: nope\n")
    r = semlaps("run", SPEC.format(frames=10), "--config", str(cfg), "--out", str(out))
    assert r.returncode == 1 and "qpos must be true or false, got 'nope'" in r.stderr and "Traceback" not in r.stderr
    # A whole number where a number is asked for is one; the config written next to the
    # outputs holds it as such.
    r = semlaps("run", SPEC.format(frames=10), "--oracle-labels", "--set", "qpos=false", "--set", "max_depth=9",
                "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert yaml.safe_load((out / "latest" / "config.yaml").read_text())["max_depth"] == 9.0


def test_run_bad_inputs_give_a_clear_error(tmp_path):
    cases = [
        (("run", str(tmp_path / "missing"), "--out", str(tmp_path / "o")), "no such file or folder"),
        (("run", str(tmp_path), "--out", str(tmp_path / "o")), "not a known dataset layout"),
        (("run", SPEC.format(frames=2), "--model", str(tmp_path / "nope.onnx"), "--out", str(tmp_path)), "not found"),
        (("eval", str(tmp_path), str(tmp_path / "gt.ply")), "not a run folder"),
    ]
    blocker = tmp_path / "file"
    blocker.write_text("")
    cases.append((("run", SPEC.format(frames=2), "--oracle-labels", "--out", str(blocker / "o")), "not writable"))
    bad_turn = ("run", SPEC.format(frames=2), "--set", "key_turn_deg=-5", "--out", str(tmp_path / "o"))
    cases.append((bad_turn, "key_turn_deg must be a number of at least 0 (0: never), got -5"))
    # Values of the wrong type, named with what they must be (not a traceback from deep inside).
    for setting, message in (("key_every=abc", "key_every must be a whole number, got 'abc'"),
                             ("frame_labels=nope", "frame_labels must be true or false, got 'nope'"),
                             ("voxel_size=true", "voxel_size must be a number, got True"),
                             ("lpn_model=3", "lpn_model must be a text (or null), got 3")):  # fmt: skip
        cases.append((("run", SPEC.format(frames=2), "--set", setting, "--out", str(tmp_path / "o")), message))
    for args, message in cases:
        r = semlaps(*args)
        assert r.returncode == 1, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert r.stderr.startswith("semlaps: error: "), r.stderr


def test_an_interrupted_run_leaves_readable_outputs(tmp_path):
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "semlaps.cli", "run", SPEC.format(frames=3000), "--oracle-labels", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "latest" / "config.yaml").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    summary = json.loads((out / "latest" / "summary.json").read_text())
    assert not summary["complete"] and 0 < summary["frames"] < 3000
    vmap = _core.VoxelMap.load(out / "latest" / "map.semlaps")
    assert vmap.frame_count == summary["frames"]  # the frame in progress was finished


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    r = semlaps(
        "run", SPEC.format(frames=30), "--oracle-labels", "--key-every", "3", "--save-labels", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    return out / "latest"


def floor_share(run: Path, pic: Path) -> tuple[float, np.ndarray]:
    """`semlaps render RUN` at 400 pixels wide: the share of the drawn pixels in the
    floor's class colour as an upward surface is shaded, and the picture."""
    from PIL import Image

    from semlaps.classes import CLASS_NAMES, colorize

    r = semlaps("render", str(run), "--out", str(pic), "--width", "400")
    assert r.returncode == 0, r.stderr
    image = np.asarray(Image.open(pic).convert("RGB"))
    drawn = image[:, :400][(image[:, :400] != 255).any(axis=2)]
    # Seen from 55 degrees above, an upward normal is shaded by 0.35 + 0.65 sin 55.
    floor = colorize(np.array([CLASS_NAMES.index("floor")]))[0] * (0.35 + 0.65 * np.sin(np.radians(55)))
    return float((np.abs(drawn.astype(float) - floor).max(axis=1) <= 6).mean()), image


def test_run_saves_a_label_image_of_every_frame(small_run):
    """Oracle labels on every 3rd frame: the frames between are labelled from the map,
    and agree with their own truth."""
    from PIL import Image

    files = sorted((small_run / "labels").glob("*.png"))
    assert [int(f.stem) for f in files] == list(range(30))
    seq = SyntheticSequence(seed=5, frames=30, width=160, height=120, sensor="kinect")
    for i in (13, 14, 28):
        labels, f = np.asarray(Image.open(files[i])), seq[i]
        assert labels.shape == f.depth.shape and labels.dtype == np.uint8
        seen = (labels > 0) & (f.labels > 0)
        assert seen.sum() > 0.8 * ((f.labels > 0) & (f.depth > 0)).sum()
        assert (labels[seen] == f.labels[seen]).mean() > 0.9


def test_render_draws_the_floor_in_its_class_colour(small_run, tmp_path):
    pic = tmp_path / "mesh.png"
    share, image = floor_share(small_run, pic)
    assert share > 0.1
    assert image.shape[1] == 400 + 170  # the picture (margin included), the legend
    assert semlaps("render", str(tmp_path / "none"), "--out", str(pic)).returncode == 1


def test_render_looks_down_the_vertical_the_run_found(tmp_path):
    """A world whose vertical is y (as the HoloLens poses have it): the run finds it from
    the camera poses and the picture shows the floor from above (with z as the
    vertical it is seen edge-on)."""
    import dataclasses

    from semlaps.pipeline import Mapper, MapperConfig, write_outputs

    z_to_y = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
    seq = SyntheticSequence(seed=5, frames=30, width=160, height=120, sensor="kinect")
    mapper = Mapper(MapperConfig(oracle_labels=True, key_every=3))
    for i in range(len(seq)):
        f = seq[i]
        mapper.step(dataclasses.replace(f, pose=z_to_y @ f.pose))
    assert mapper.vertical_axis == "y"
    write_outputs(mapper, tmp_path, complete=True)
    assert floor_share(tmp_path, tmp_path / "mesh.png")[0] > 0.1
    summary = json.loads((tmp_path / "summary.json").read_text())
    (tmp_path / "summary.json").write_text(json.dumps({**summary, "up": "z"}))
    assert floor_share(tmp_path, tmp_path / "mesh.png")[0] < 0.02


def test_segconvnet_labels_a_room_alike_whichever_world_axis_is_up():
    """SegConvNet's gravity inputs (each segment's height above the floor and its normal's
    up component) follow the vertical the run finds: in a room whose world has y up (as
    the HoloLens poses have it) the floor is at height 0 and faces up, as with z up, and
    the room is labelled as well."""
    import dataclasses

    from semlaps.classes import nyu40_to_scannet20
    from semlaps.evaluation import confusion_matrix, scores
    from semlaps.pipeline import Mapper, MapperConfig, labels_at
    from semlaps.segments import GRAVITY

    z_to_y = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64)
    seq = SyntheticSequence(seed=1001, frames=60, width=160, height=120, sensor="kinect")
    gt = seq.scene.gt_mesh()
    seen = seq.visible_vertices(gt["vertices"], every=5)
    truth = nyu40_to_scannet20(gt["labels"][seen])
    results = {}
    for name, turn in (("z", np.eye(3)), ("y", z_to_y)):
        mapper = Mapper(MapperConfig(frame_labels=False))
        move = np.eye(4)
        move[:3, :3] = turn
        for i in range(len(seq)):
            f = seq[i]
            mapper.step(dataclasses.replace(f, pose=move @ f.pose))
        assert mapper.vertical_axis == name
        refined = mapper.refine()
        points = np.ascontiguousarray(gt["vertices"][seen] @ turn.T, np.float32)
        fused = mapper.map.transfer_labels(points, radius=0.05)["labels"].astype(np.int64)
        pred = labels_at(refined.centers, refined.voxel_labels.astype(np.int64), points, 0.05, fallback=fused)
        gravity = refined.segments.inputs["features"][:, GRAVITY]
        results[name] = (scores(confusion_matrix(truth, pred)).miou, gravity)
    (miou_z, gravity_z), (miou_y, gravity_y) = results["z"], results["y"]
    # The floor is at height 0 and faces up in both worlds.
    for gravity in (gravity_z, gravity_y):
        floor = gravity[:, 1] > 0.9
        assert floor.sum() > 20 and np.median(np.abs(gravity[floor, 0])) < 0.05
    assert miou_z > 0.6 and abs(miou_y - miou_z) < 0.03, (miou_z, miou_y)


def test_view_logs_the_run_to_an_rrd_file(small_run, tmp_path):
    pytest.importorskip("rerun", reason="semlaps view needs the viz extra (rerun-sdk)")
    rrd = tmp_path / "run.rrd"
    r = semlaps("view", str(small_run), "--data", SPEC.format(frames=30), "--every", "10", "--save", str(rrd))
    assert r.returncode == 0, r.stderr
    assert "30 label images" in r.stdout and "3 frames" in r.stdout and "z up" in r.stdout, r.stdout
    assert rrd.stat().st_size > 100_000


def test_every_frame_gets_a_label_image_from_the_map_better_than_the_lpns():
    """Held-out room, shipped models, key-frames every 10: the map's labels seen from
    each frame (SegConvNet's where refined) beat the LPN's own labels on the key-frames,
    and label the frames in between, which the LPN never sees."""
    from semlaps.evaluation import confusion_matrix, scores
    from semlaps.pipeline import Mapper, MapperConfig

    seq = SyntheticSequence(seed=1000, frames=80, width=160, height=120, sensor="kinect")
    mapper = Mapper(MapperConfig())
    counts = {k: np.zeros((21, 21), np.int64) for k in ("lpn", "map@key", "map@other", "fused@other")}
    labelled = []
    for i in range(len(seq)):
        f = seq[i]
        r = mapper.step(f)
        assert r.labels is not None and r.labels.shape == f.depth.shape and r.labels.dtype == np.uint8
        assert (r.labels[_core.fill_thin_depth_holes(f.depth) <= 0] == 0).all()  # no depth, no label
        assert (r.lpn_labels is not None) == r.key_frame and r.ms["labels"] > 0
        if i < 20:
            continue  # the map is young
        truth = f.labels.astype(np.int64) * (f.depth > 0)
        if r.key_frame:
            counts["lpn"] += confusion_matrix(truth, r.lpn_labels)
            counts["map@key"] += confusion_matrix(truth, r.labels)
        else:
            counts["map@other"] += confusion_matrix(truth, r.labels)
            fused = mapper.map.labels_in_view(f.depth, f.intrinsics, f.pose)
            counts["fused@other"] += confusion_matrix(truth, fused)
            labelled.append(((r.labels > 0) & (truth > 0)).sum() / (truth > 0).sum())
    miou = {k: scores(c).miou for k, c in counts.items()}
    # Measured: LPN 0.468, the map at key-frames 0.812, between them 0.665 (fusion alone 0.396),
    # labelled 0.88 of the pixels between key-frames (the rest not yet seen by a key-frame).
    assert miou["map@key"] > miou["lpn"] + 0.15, miou
    assert miou["map@other"] > 0.55 and miou["map@other"] > miou["fused@other"] + 0.1, miou
    assert np.median(labelled) > 0.8, np.median(labelled)


def test_a_fast_camera_gets_key_frames_where_it_moved_or_turned_enough():
    """A walk seen at 5 frames per second (about 0.09 m and 5 degrees per frame): besides
    every key_every-th frame, a key-frame comes as soon as the camera has moved key_move_m
    or turned key_turn_deg since the last one, so the label images between key-frames
    keep up with what the camera sees."""
    from semlaps.pipeline import Mapper, MapperConfig

    seq = SyntheticSequence(seed=5, frames=40, width=80, height=60, fps=5.0)

    def moved_turned(a, b):
        cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
        return np.linalg.norm(b[:3, 3] - a[:3, 3]), np.degrees(np.arccos(np.clip(cos, -1, 1)))

    # The rule, frame by frame, from the poses alone.
    expected, last = [], None
    for i, pose in enumerate(seq.poses):
        key = last is None or i - last[0] >= 10
        if not key:
            moved, turned = moved_turned(last[1], pose)
            key = moved >= 0.3 or turned >= 20.0
        expected.append(key)
        last = (i, pose) if key else last

    def mapped(**settings):
        mapper = Mapper(MapperConfig(oracle_labels=True, **settings))
        flags, labelled = [], []
        for i in range(len(seq)):
            f = seq[i]
            r = mapper.step(f)
            flags.append(r.key_frame)
            seen = (f.labels > 0) & (f.depth > 0)
            if not r.key_frame:
                labelled.append(((r.labels > 0) & seen).sum() / seen.sum())
        return flags, np.mean(labelled)

    flags, labelled = mapped()
    assert flags == expected and sum(flags) > 8, "".join("K" if k else "." for k in flags)
    still, labelled_still = mapped(key_move_m=0, key_turn_deg=0)
    assert still == [i % 10 == 0 for i in range(len(seq))]
    # Measured: 11 key-frames label 0.86 of the pixels between them; 4 (every 10th) label 0.67.
    assert labelled > labelled_still + 0.1, (labelled, labelled_still)


def test_key_frames_keep_up_with_the_fast_hololens_walk(hololens):
    """Real data: the HoloLens walk moves about 0.7 m and turns about 36 degrees per 10
    frames. With the motion triggers the LPN keeps its prior views (it drops them after
    jumps of 0.5 m or 30 degrees) and far more of each frame's depth gets a label."""
    from semlaps.datasets import open_dataset
    from semlaps.pipeline import Mapper, MapperConfig

    ds = open_dataset(hololens)

    def mapped(**settings):
        mapper = Mapper(MapperConfig(segconv=False, **settings))
        keys, labelled = 0, []
        for i in range(len(ds)):
            f = ds[i]
            r = mapper.step(f)
            keys += r.key_frame
            labelled.append((r.labels[f.depth > 0] > 0).mean())
        return keys, mapper.runtime.resets, np.mean(labelled)

    # Measured: 39 key-frames, 1 reset, 0.89 labelled; every 10th frame: 15, 13, 0.75.
    keys, resets, labelled = mapped()
    keys_still, resets_still, labelled_still = mapped(key_move_m=0, key_turn_deg=0)
    assert (keys_still, resets_still) == (15, 13)
    assert keys > 30 and resets <= 2
    assert labelled > labelled_still + 0.08, (labelled, labelled_still)


def test_the_hololens_floor_and_walls_come_out_as_floor_and_wall(hololens):
    """Real data, which no shipped model was trained on (no ground truth: proxies from the
    map's geometry). The run finds that y is up; most of the floor comes out as floor, and
    the high vertical surfaces more as wall than as anything else."""
    from semlaps.classes import CLASS_NAMES
    from semlaps.datasets import open_dataset
    from semlaps.pipeline import Mapper, MapperConfig
    from semlaps.render import vertex_normals

    ds = open_dataset(hololens)
    mapper = Mapper(MapperConfig(frame_labels=False))
    for i in range(len(ds)):
        mapper.step(ds[i])
    assert mapper.vertical_axis == "y"
    mesh = mapper.mesh()
    v, faces, labels = mesh["vertices"], mesh["faces"], mesh["labels"]
    normals = vertex_normals(v, faces)
    height, up = v[:, 1], normals[:, 1]
    floor = np.percentile(height[up > 0.8], 10)
    floor_level = (up > 0.8) & (height < floor + 0.15)
    high_vertical = (np.abs(up) < 0.3) & (height > floor + 1.2)
    share = {name: np.bincount(labels[mask], minlength=21) / mask.sum()
             for name, mask in (("floor", floor_level), ("walls", high_vertical))}  # fmt: skip
    # Measured with the shipped models: 0.85 of the floor is floor, 0.41 of the high vertical
    # surfaces wall (cabinet 0.24, curtain 0.12 next). Without the LPN's tone matching 0.66 and
    # 0.34; with the SegConvNet shipped before the up-normal one as well, 0.55 and 0.27 (README).
    assert share["floor"][CLASS_NAMES.index("floor")] > 0.78, share["floor"]
    wall = share["walls"][CLASS_NAMES.index("wall")]
    assert wall > 0.37 and wall == share["walls"].max(), share["walls"]


def test_one_pixel_depth_gaps_get_labels_too():
    """A moiré of one-pixel lines without depth (as the HoloLens has) is filled before the
    map is read, so the label image has no such lines."""
    from semlaps.pipeline import Mapper, MapperConfig

    seq = SyntheticSequence(seed=5, frames=5, width=80, height=60)
    mapper = Mapper(MapperConfig(oracle_labels=True, key_every=2))
    for i in range(4):
        mapper.step(seq[i])
    f = seq[4]
    holed = f.depth.copy()
    holed[::5] = 0.0
    holed[:, ::7] = 0.0
    full = mapper.labels_in_view(f.depth, f.intrinsics, f.pose)
    lines = mapper.labels_in_view(holed, f.intrinsics, f.pose)
    raw = mapper.map.labels_in_view(holed, f.intrinsics, f.pose)
    gaps = (holed == 0) & (f.depth > 0)
    gaps[0], gaps[-1], gaps[:, 0], gaps[:, -1] = False, False, False, False  # the border stays a gap
    assert (raw[gaps] == 0).all() and gaps.sum() > 1000
    # Measured: 0.88 of the gap pixels as without the gaps, 0.89 labelled (0.997 without them):
    # depth filled across an edge can land between two surfaces.
    assert (lines[gaps] == full[gaps]).mean() > 0.8 and (lines[gaps] > 0).mean() > 0.8


def test_timing_rows_count_the_segments_each_key_frame_changed_and_re_ran():
    from semlaps.pipeline import WORK, Mapper, MapperConfig

    seq = SyntheticSequence(seed=5, frames=120, width=80, height=60, sensor="kinect")
    mapper = Mapper(MapperConfig(oracle_labels=True, key_every=10, frame_labels=False))
    rows = []
    for i in range(len(seq)):
        r = mapper.step(seq[i])
        assert r.work == {name: mapper.timings[-1][name] for name in WORK}
        if not r.key_frame:
            assert r.work == dict.fromkeys(WORK, 0)
            continue
        assert r.work["segments"] == mapper.segments.segment_count
        if r.work["segments"]:
            assert r.work["segconv_rows"] == mapper.refiner.last.recomputed <= r.work["segments"]
        rows.append(r.work)
    first = next(w for w in rows if w["segments"])
    assert first["segments_changed"] == first["segconv_rows"] == first["segments"]  # all of them new
    # Later, the segments that neither changed nor see a change within reach are not re-run.
    # Measured: 1262 of 1305 and 1267 of 1351 on the last two key-frames.
    assert any(0 < w["segconv_rows"] < w["segments"] for w in rows)
    assert mapper.work_summary()["segments"] == np.median([w["segments"] for w in rows])


def test_frame_labels_can_be_turned_off():
    from semlaps.pipeline import Mapper, MapperConfig

    seq = SyntheticSequence(seed=5, frames=3, width=80, height=60)
    mapper = Mapper(MapperConfig(frame_labels=False, oracle_labels=True, key_every=2))
    results = [mapper.step(seq[i]) for i in range(3)]
    assert [r.labels is None for r in results] == [False, True, False]
    np.testing.assert_array_equal(results[0].labels, seq[0].labels)  # the oracle's own
    assert all(r.ms["labels"] == 0 for r in results)


def test_label_images_refuse_bad_input_with_a_clear_message():
    from semlaps.pipeline import Mapper, MapperConfig

    seq = SyntheticSequence(seed=5, frames=2, width=80, height=60)
    mapper = Mapper(MapperConfig(oracle_labels=True))
    mapper.step(seq[0])
    f = seq[1]
    with pytest.raises(ValueError, match="give both or neither"):
        mapper.map.labels_in_view(f.depth, f.intrinsics, f.pose, segments=mapper.segments)
    with pytest.raises(ValueError, match=r"shape \(4, 4\)"):
        mapper.labels_in_view(f.depth, f.intrinsics, np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        mapper.labels_in_view(f.depth, f.intrinsics, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="fx, fy > 0"):
        mapper.labels_in_view(f.depth, np.diag([0.0, 1.0, 1.0]), f.pose)
    # Nothing changed: the same image as before the bad calls.
    np.testing.assert_array_equal(mapper.labels_in_view(f.depth, f.intrinsics, f.pose), mapper.step(f).labels)


# Run in a fresh process: the threads that exist right after numpy's import are
# OpenBLAS's workers; the script prints the CPU seconds they used while mapping.
BLAS_THREADS_SCRIPT = """
import os
main = set(os.listdir("/proc/self/task"))
import numpy as np
workers = set(os.listdir("/proc/self/task")) - main

def cpu_seconds():
    ticks = 0
    for tid in workers:
        fields = open(f"/proc/self/task/{tid}/stat").read().rsplit(")", 1)[1].split()
        ticks += int(fields[11]) + int(fields[12])  # utime, stime
    return ticks / os.sysconf("SC_CLK_TCK")

from semlaps.pipeline import Mapper, MapperConfig
from semlaps.synthetic import SyntheticSequence

seq = SyntheticSequence(seed=5, frames=6, width=160, height=120, sensor="kinect")
mapper = Mapper(MapperConfig(key_every=2))
before = cpu_seconds()
for i in range(len(seq)):
    mapper.step(seq[i])
print(len(workers), cpu_seconds() - before)
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads thread CPU times from Linux's /proc")
def test_openblas_threads_stay_idle_while_mapping():
    """numpy's BLAS threads spin on the cores for about 0.1 s after a call they ran
    (a long dot product, say), taking them from the stages that follow: the tone
    statistics' np.dot once made the LPN, QPOS and SegConvNet twice as slow on 2 cores."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", BLAS_THREADS_SCRIPT], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    workers, seconds = out.stdout.split()
    if int(workers) == 0:
        pytest.skip("numpy's BLAS runs no threads here (one core)")
    # Measured: 0.20 s over the 6 frames (3 key-frames) with the dot product, 0.00 s without.
    assert float(seconds) < 0.05
