"""LPN: the network's variants, training (loss goes down, checkpoints resume, DDP),
ONNX export parity with torch, and the sequential onnxruntime runtime."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the LPN needs the train extra (torch)")

from semlaps.models import LPN, LPNConfig  # noqa: E402
from semlaps.models.export import FrameStep, export_onnx, input_names  # noqa: E402
from semlaps.runtime import LPNRuntime, ModelError  # noqa: E402
from semlaps.synthetic import SyntheticSequence  # noqa: E402
from semlaps.train.lpn import (  # noqa: E402
    CheckpointError,
    TrainOptions,
    load_checkpoint,
    load_model,
    train,
    with_warp,
)
from semlaps.train.samples import MultiViewSamples, view_groups  # noqa: E402

SIZE = (96, 128)
SPEC = "synthetic:seed={seed},frames=9,width=128,height=96,sensor=kinect"


def _tiny(seed: int) -> SyntheticSequence:
    return SyntheticSequence(seed=seed, frames=9, width=128, height=96, sensor="kinect")


def _options(out: Path, **kw) -> TrainOptions:
    base = dict(
        out=out,
        model=LPNConfig(backbone="small"),
        step=2,
        window=4,
        size=SIZE,
        epochs=3,
        batch_size=2,
        lr=2e-3,
        augment=False,
    )
    base.update(kw)
    return TrainOptions(**base)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A tiny multi-view LPN trained for three epochs on two short synthetic walks."""
    out = tmp_path_factory.mktemp("lpn")
    train(_options(out), [_tiny(1), _tiny(2)], [_tiny(3)])
    return out


def test_view_groups_take_the_nearest_grid_frames():
    assert view_groups(100, 3, 20, 80)[:2] == [[0, 20, 40], [20, 0, 40]]
    assert view_groups(100, 3, 20, 20) == [[20, 0, 40], [40, 20, 60], [60, 40, 80]]
    assert view_groups(10, 3, 20, 80) == []


def test_samples_keep_geometry_consistent_under_augmentation():
    """After scale, crop and flip, a pixel of one view still back-projects to the
    point the other view sees at its re-projection."""
    from semlaps.models.warp import backward_warp, level_depth, level_intrinsics
    from semlaps.train.samples import Augment

    seq = SyntheticSequence(seed=2, frames=41, width=160, height=128, sensor="exact")
    s = MultiViewSamples([seq], 2, 20, 20, (128, 160), (96, 128), Augment(flip=1.0), seed=3)
    x = s[0]
    k, d, p = x["k"], x["depth"], x["pose"]
    # Paint the source view's world coordinates and warp them into the reference view.
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    kl = level_intrinsics(k[1:2], 2)[0]
    dl = level_depth(d[1:2], 2)[0, 0]
    cam = torch.stack([(u - kl[0, 2]) / kl[0, 0] * dl, (v - kl[1, 2]) / kl[1, 1] * dl, dl])
    world = torch.einsum("ij,jhw->ihw", p[1, :3, :3], cam) + p[1, :3, 3, None, None]
    warped, mask = backward_warp(
        world[None], level_depth(d[1:2], 2), level_depth(d[0:1], 2), level_intrinsics(k[0:1], 2), p[0:1], p[1:2]
    )
    kr, dr = level_intrinsics(k[0:1], 2)[0], level_depth(d[0:1], 2)[0, 0]
    cam_r = torch.stack([(u - kr[0, 2]) / kr[0, 0] * dr, (v - kr[1, 2]) / kr[1, 1] * dr, dr])
    world_r = torch.einsum("ij,jhw->ihw", p[0, :3, :3], cam_r) + p[0, :3, 3, None, None]
    m = mask[0, 0] > 0
    assert m.float().mean() > 0.3
    err = (warped[0] - world_r).norm(dim=0)[m]
    assert float(err.median()) < 0.03


@pytest.mark.parametrize(
    "config",
    [
        LPNConfig(backbone="small"),
        LPNConfig(backbone="small", depth_encoder=False),
        LPNConfig(backbone="small", fusion="none"),
        LPNConfig(backbone="small", fusion="logits", warp="splat"),
    ],
    ids=lambda c: c.name + "-" + c.warp,
)
def test_variants_predict_every_pixel(config):
    model = LPN(config)
    b, n, (h, w) = 2, 3, SIZE
    k = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]]).expand(b, n, 3, 3)
    pose = torch.eye(4).expand(b, n, 4, 4)
    ref, own = model(torch.rand(b, n, 3, h, w), torch.rand(b, n, 1, h, w) + 1, k, pose, torch.tensor([0, 2]))
    assert ref.shape == (b, 21, h, w) and own.shape == (b, n, 21, h, w)
    assert torch.isfinite(ref).all()


def test_image_size_must_be_a_multiple_of_16():
    with pytest.raises(ValueError, match="multiple of 16"):
        LPN(LPNConfig(backbone="small")).encode(torch.rand(1, 3, 100, 128), torch.rand(1, 1, 100, 128))


def test_training_lowers_the_loss_and_resumes(trained):
    ckpt = load_checkpoint(trained / "last.pt")
    losses = [h["loss"] for h in ckpt["history"]]
    assert len(losses) == 3 and losses[-1] < 0.9 * losses[0], losses
    assert ckpt["epoch"] == 3 and ckpt["step"] > 0
    assert (trained / "best.pt").is_file() and (trained / "history.json").is_file()
    # Resuming continues the same run: the step count goes on and history grows.
    out = trained.parent / "resumed"
    out.mkdir()
    (out / "last.pt").write_bytes((trained / "last.pt").read_bytes())
    result = train(_options(out, epochs=4, resume=True), [_tiny(1), _tiny(2)])
    resumed = load_checkpoint(out / "last.pt")
    assert [h["epoch"] for h in result["history"]] == [1, 2, 3, 4]
    assert resumed["step"] == ckpt["step"] * 4 // 3


def test_a_checkpoint_of_another_variant_is_refused(trained):
    with pytest.raises(CheckpointError, match="lpn-base-small-rgbd"):
        load_model(trained / "last.pt", LPNConfig(backbone="small", fusion="none"))
    with pytest.raises(CheckpointError):
        train(_options(trained, model=LPNConfig(backbone="large"), resume=True), [_tiny(1)])
    bad = trained.parent / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(bad)


def test_checkpoints_and_exports_carry_the_tone_range_of_the_training_rooms(trained, tmp_path):
    """train-lpn records its training rooms' brightness and contrast (`semlaps.tone`),
    export-lpn writes them into the ONNX metadata, and the runtime matches to them. A
    broken range is refused by name; an export without one (as before the range) runs
    without matching."""
    from semlaps.cli import main
    from semlaps.tone import ToneRange, tone_range

    ckpt = load_checkpoint(trained / "last.pt")
    assert ckpt["tone_range"] == tone_range([_tiny(1), _tiny(2)]).to_dict()
    out = tmp_path / "lpn.onnx"
    assert main(["export-lpn", str(trained / "last.pt"), "--out", str(out), "--size", "96x128", "--slots", "2"]) == 0
    assert LPNRuntime(out).tone.target == ToneRange.from_dict(ckpt["tone_range"])
    model = load_model(trained / "last.pt")
    bad = export_onnx(model, tmp_path / "bad.onnx", SIZE, slots=2,
                      extra={"tone_range": {"brightness": [200, 100], "contrast": [10, 20]}})  # fmt: skip
    with pytest.raises(ModelError, match="brightness"):
        LPNRuntime(bad)
    assert LPNRuntime(export_onnx(model, tmp_path / "older.onnx", SIZE, slots=2)).tone is None


def test_ddp_with_two_gloo_processes(tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "semlaps.cli", "train-lpn", "--train", SPEC.format(seed=1), SPEC.format(seed=2)]
    cmd += ["--out", str(out), "--backbone", "small", "--size", "96x128", "--step", "2", "--window", "4"]
    cmd += ["--epochs", "1", "--batch-size", "1", "--max-steps", "2"]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 2
    assert ckpt["history"][0]["loss"] > 0


def _frames(n: int = 4):
    seq = SyntheticSequence(seed=2, frames=61, width=128, height=96, sensor="exact")
    return [seq[i] for i in range(0, 20 * n, 20)][:n]


@pytest.mark.parametrize("warp", ["backward", "splat"])
def test_onnx_matches_torch(trained, tmp_path, warp):
    model = with_warp(load_model(trained / "last.pt"), warp)
    path = export_onnx(model, tmp_path / f"lpn-{warp}.onnx", SIZE, slots=2)
    rt = LPNRuntime(path, views=3, key_every=1)
    frames = _frames(3)
    step = FrameStep(model)
    for i, f in enumerate(frames):
        feed = rt._feed(*rt._prepare(f.color, f.depth, f.intrinsics), f.pose)
        assert feed["prior_valid"].sum() == min(i, 2) and feed["prior_pose"].shape[1] == max(min(i, 2), 1)
        pred = rt(f)
        names = input_names(model)
        with torch.no_grad():
            logits = step(*(torch.from_numpy(feed[n]) for n in names))[0]
            expected = torch.softmax(logits, 1)[0].permute(1, 2, 0).numpy()
        assert np.abs(pred.probs - expected).max() < 1e-4
        assert pred.views == 1 + min(i, 2)
        np.testing.assert_allclose(pred.probs.sum(axis=2), 1.0, atol=1e-5)


def _grid_sample_model(channels: int, size: tuple[int, int], out: tuple[int, int]):
    """A graph of two GridSample nodes on x (n, C, H, W) at grid (n, h, w, 2), n dynamic:
    bilinear (what the warp samples features with) and nearest."""
    from onnx import TensorProto, helper

    (h, w), (oh, ow) = size, out
    nodes = [
        helper.make_node("GridSample", ["x", "grid"], [name], name=name, align_corners=1, mode=mode,
                         padding_mode="zeros")
        for name, mode in (("bilinear", "bilinear"), ("nearest", "nearest"))
    ]  # fmt: skip
    graph = helper.make_graph(
        nodes,
        "g",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", channels, h, w]),
            helper.make_tensor_value_info("grid", TensorProto.FLOAT, ["n", oh, ow, 2]),
        ],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n", channels, oh, ow]) for n in ("bilinear", "nearest")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def test_bilinear_grid_samples_become_gathers_with_the_same_values():
    """The rewrite gives onnxruntime's own GridSample values, for one view and several,
    samples off the map (zero padding) and on its corners included; nearest stays."""
    import onnx
    import onnxruntime as ort

    from semlaps.models.gather_sampling import replace_grid_samples

    model = _grid_sample_model(5, (7, 9), (4, 6))
    rewritten = onnx.ModelProto()
    rewritten.CopyFrom(model)
    assert replace_grid_samples(rewritten) == 1
    onnx.checker.check_model(rewritten, full_check=True)
    ops = [n.op_type for n in rewritten.graph.node]
    assert ops.count("GridSample") == 1 and "Gather" in ops
    assert replace_grid_samples(rewritten) == 0, "nothing left to rewrite"
    ours, theirs = (ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
                    for m in (rewritten, model))  # fmt: skip
    rng = np.random.default_rng(3)
    for n in (1, 3):
        feed = {
            "x": rng.normal(size=(n, 5, 7, 9)).astype(np.float32),
            "grid": rng.uniform(-1.3, 1.3, size=(n, 4, 6, 2)).astype(np.float32),
        }
        # Corners, just off an edge, and far off the map.
        feed["grid"][0, 0] = [[-1, -1], [1, 1], [-1, 1], [1.0001, 0], [2.5, 0], [0, -3]]
        got, want = ours.run(None, feed), theirs.run(None, feed)
        assert np.abs(got[0] - want[0]).max() < 1e-5
        np.testing.assert_array_equal(got[1], want[1])
        assert (got[0][0, :, 0, 4:] == 0).all() and (got[0][0, :, 0, :4] != 0).all()


def test_volume_grid_samples_are_left_alone():
    """From opset 20 GridSample also samples volumes (5-D), which the rewrite does not
    cover; 4-D nodes there are still rewritten."""
    from onnx import TensorProto, helper

    from semlaps.models.gather_sampling import replace_grid_samples

    def model(rank: int):
        node = helper.make_node("GridSample", ["x", "grid"], ["y"], align_corners=1, mode="linear")
        x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2] + [4] * (rank - 2))
        grid = helper.make_tensor_value_info("grid", TensorProto.FLOAT, [1] + [3] * (rank - 2) + [rank - 2])
        y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
        return helper.make_model(
            helper.make_graph([node], "g", [x, grid], [y]), opset_imports=[helper.make_opsetid("", 20)]
        )

    assert replace_grid_samples(model(5)) == 0
    assert replace_grid_samples(model(4)) == 1


def test_the_shipped_lpn_samples_its_prior_views_by_gathers():
    import onnx

    from semlaps.models.gather_sampling import replace_grid_samples
    from semlaps.runtime.lpn import DEFAULT_MODEL

    assert replace_grid_samples(onnx.load(str(DEFAULT_MODEL))) == 0


def test_runtime_takes_zero_to_m_prior_views(trained, tmp_path):
    model = load_model(trained / "last.pt")
    path = export_onnx(model, tmp_path / "lpn.onnx", SIZE, slots=2)
    frames = _frames(4)
    # With no prior view the multi-view model is its own single-view network (LPN-S).
    single = LPNRuntime(path, views=1)
    f = frames[0]
    rgb = torch.from_numpy(f.color).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        logits4 = model.decode(model.encode(rgb, torch.from_numpy(f.depth)[None, None]))
    # Probabilities at the decoder's stride 4; labels of the logits upsampled as in training.
    pred = single(f)
    assert np.abs(pred.probs - torch.softmax(logits4, 1)[0].permute(1, 2, 0).numpy()).max() < 1e-4
    agree = pred.labels == model.upsample(logits4)[0].argmax(0).numpy()
    assert agree.mean() > 0.999, agree.mean()
    for views in (1, 2, 3):
        rt = LPNRuntime(path, views=views, key_every=1)
        used = [rt(f).views for f in frames]
        assert used == [min(i + 1, views) for i in range(4)]
    with pytest.raises(ValueError, match="1 to 3 views"):
        LPNRuntime(path, views=4)


def test_labels_are_computed_when_first_read(trained, tmp_path, monkeypatch):
    """Mapping fuses only the probabilities: a prediction's labels (and a pipeline
    frame's LPN labels) are upsampled when first read, once."""
    import semlaps.runtime.lpn as lpn_runtime
    from semlaps.pipeline import Mapper, MapperConfig

    calls = []
    native = lpn_runtime._core.upsampled_labels
    monkeypatch.setattr(lpn_runtime._core, "upsampled_labels", lambda *a: calls.append(a) or native(*a))
    path = export_onnx(load_model(trained / "last.pt"), tmp_path / "lpn.onnx", SIZE, slots=2)
    f = _frames(1)[0]
    pred = LPNRuntime(path)(f)
    assert calls == []
    first = pred.labels
    assert len(calls) == 1 and pred.labels is first and first.shape == f.depth.shape
    result = Mapper(MapperConfig(lpn_model=str(path), qpos=False, segconv=False)).step(f)
    assert result.key_frame and len(calls) == 1 and result.labels is not None
    assert np.array_equal(result.lpn_labels, first) and len(calls) == 2


def _upsampled_in_the_graph(path: Path):
    """The export at `path` as exports were before they ended at the decoder's stride: the
    logits upsampled to the input size in the graph (bilinear, half-pixel centres)."""
    import onnx

    proto = onnx.load(str(path))
    assert proto.graph.output[0].name == "logits"
    h = onnx.helper
    factors = onnx.numpy_helper.from_array(np.array([1, 1, 4, 4], np.float32))
    scales = h.make_node("Constant", [], ["scales"], value=factors)
    resize = h.make_node(
        "Resize", ["logits4", "", "scales"], ["logits"], mode="linear", coordinate_transformation_mode="half_pixel"
    )
    for node in proto.graph.node:
        node.output[:] = ["logits4" if o == "logits" else o for o in node.output]
    proto.graph.node.extend([scales, resize])
    del proto.graph.output[0].type.tensor_type.shape.dim[:]
    return proto


def test_exports_with_logits_at_the_input_size_still_run_and_give_the_same_labels(trained, tmp_path):
    """Exports end in the decoder's stride-4 logits; one from before, which upsampled them
    to the input size in the graph, gives probabilities there and the same labels."""
    import onnx

    path = export_onnx(load_model(trained / "last.pt"), tmp_path / "lpn.onnx", SIZE, slots=2)
    old = tmp_path / "old.onnx"
    onnx.save(_upsampled_in_the_graph(path), str(old))
    new_rt, old_rt = LPNRuntime(path, key_every=1), LPNRuntime(old, key_every=1)
    for f in _frames(3):
        a, b = new_rt(f), old_rt(f)
        assert a.probs.shape == (SIZE[0] // 4, SIZE[1] // 4, 21) and b.probs.shape == (*SIZE, 21)
        np.testing.assert_allclose(b.probs.sum(axis=2), 1.0, atol=1e-5)
        agree = (a.labels == b.labels).mean()
        assert agree > 0.999, agree


def test_exports_with_probabilities_still_run_and_give_the_same_labels(trained, tmp_path):
    """Exports end in the logits, whose softmax the runtime takes natively; an export from
    before that (a Softmax node after the upsampling, no `scores` in the metadata) gives
    the same as one with the upsampled logits."""
    import json

    import onnx

    path = export_onnx(load_model(trained / "last.pt"), tmp_path / "lpn.onnx", SIZE, slots=2)
    proto = _upsampled_in_the_graph(path)
    logits = tmp_path / "logits.onnx"
    onnx.save(proto, str(logits))
    softmax = onnx.helper.make_node("Softmax", ["logits"], ["probs"], axis=1)
    proto.graph.node.append(softmax)
    proto.graph.output[0].name = "probs"
    entry = next(p for p in proto.metadata_props if p.key == "semlaps")
    meta = json.loads(entry.value)
    assert meta.pop("scores") == "logits"
    entry.value = json.dumps(meta)
    old = tmp_path / "old.onnx"
    onnx.save(proto, str(old))
    new_rt, old_rt = LPNRuntime(logits, key_every=1), LPNRuntime(old, key_every=1)
    assert new_rt.logits and not old_rt.logits
    for f in _frames(3):
        a, b = new_rt(f), old_rt(f)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert np.abs(a.probs - b.probs).max() < 1e-5
    entry.value = json.dumps({**meta, "scores": "votes"})
    onnx.save(proto, str(old))
    with pytest.raises(ModelError, match="unknown class scores 'votes'"):
        LPNRuntime(old)


def test_profiled_steps_split_into_encoder_reprojection_and_decoder():
    """Node records of two runs, named as torch's exporter names an LPN's nodes: each run's
    time per part, the graph's own operations by where they run."""
    from semlaps.runtime.lpn import part_times

    def node(ts, dur, name):
        return {"cat": "Node", "ts": ts, "dur": dur, "name": f"{name}_kernel_time"}

    run = [
        node(1, 100, "/Sub"),  # the input's normalisation: encoder
        node(2, 2000, "/stages.0/stages.0.0/Conv"),
        node(3, 300, "/ssma.0/Mul"),
        node(4, 400, "/latent.2/latent.2.0/Conv"),
        node(5, 50, "/decoder/Resize"),  # the decoder starts on the coarse level ...
        node(6, 700, "/GridSample_3"),  # ... while a finer one is still re-projected
        node(7, 60, "/Add_5"),
        node(8, 500, "/decoder/head/head.1/Conv"),
        node(9, 80, "logits_nchwc"),  # the logits' upsampling
    ]
    events = [{"cat": "Session", "name": "model_run", "ts": 0, "dur": 20}, *run]
    events += [{"cat": "Session", "name": "model_run", "ts": 100, "dur": 10}, node(101, 1000, "/stages.2/Conv")]
    first, second = part_times(events)
    assert first == {"encoder": 2.8, "reprojection": 0.76, "decoder": 0.63}
    assert second == {"encoder": 1.0, "reprojection": 0.0, "decoder": 0.0}


def test_the_pipeline_times_the_lpns_parts_when_asked(tmp_path):
    """`lpn_profile`: every key-frame's LPN time split as in the paper's table, in the
    timing rows, the summary and the printed table; without it none of that."""
    from semlaps.cli_run import timing_table
    from semlaps.pipeline import LPN_STAGES, Mapper, MapperConfig

    seq = SyntheticSequence(seed=3, frames=12, width=160, height=120, sensor="kinect")
    mapper = Mapper(MapperConfig(key_every=4, lpn_profile=True, segconv=False))
    for i in range(len(seq)):
        mapper.step(seq[i])
    summary = mapper.timing_summary()
    keys = [r for r in mapper.timings if r["key_frame"]]
    assert len(keys) == 3
    for r in keys:
        parts = [r[s] for s in LPN_STAGES]
        # The kernels' time: all of a step but onnxruntime's own overhead, and less than
        # the stage, which also prepares the inputs and takes the softmax.
        assert min(parts) > 0 and 0.5 * r["lpn"] < sum(parts) < r["lpn"], r
    assert all(r[s] == 0 for r in mapper.timings if not r["key_frame"] for s in LPN_STAGES)
    table = timing_table(summary)
    assert "  encoder" in table and "  reprojection" in table and "  decoder" in table
    plain = Mapper(MapperConfig(key_every=4, segconv=False))
    plain.step(seq[0])
    assert "key:lpn_encoder" not in plain.timing_summary() and "encoder" not in timing_table(plain.timing_summary())
    with pytest.raises(ValueError, match="profile=True"):
        plain.runtime.part_times()


def test_runtime_resets_when_the_pose_jumps(trained, tmp_path):
    path = export_onnx(load_model(trained / "last.pt"), tmp_path / "lpn.onnx", SIZE, slots=2)
    rt = LPNRuntime(path, key_every=1)
    frames = _frames(3)
    rt(frames[0])
    rt(frames[1])
    jumped = frames[2].pose.copy()
    jumped[:3, 3] += 2.0
    pred = rt.step(frames[2].color, frames[2].depth, frames[2].intrinsics, jumped, frames[2].index)
    assert pred.views == 1 and rt.resets == 1


def test_runtime_rejects_bad_inputs(trained, tmp_path):
    path = export_onnx(load_model(trained / "last.pt"), tmp_path / "lpn.onnx", SIZE, slots=2)
    rt = LPNRuntime(path)
    f = _frames(1)[0]
    with pytest.raises(ValueError, match="same size"):
        rt.step(f.color[:50], f.depth, f.intrinsics, f.pose)
    missing = np.full((4, 4), np.inf)
    with pytest.raises(ValueError, match="non-finite"):
        rt.step(f.color, f.depth, f.intrinsics, missing)
    # Frames of another size are resized to the model's, labels come back at the frame's.
    big = SyntheticSequence(seed=2, frames=1, width=256, height=192, sensor="exact")[0]
    pred = rt(big)
    assert pred.probs.shape == (24, 32, 21) and pred.labels.shape == (192, 256)
    other = tmp_path / "other.onnx"
    import onnx

    h = onnx.helper
    x = h.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = h.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = h.make_graph([h.make_node("Identity", ["x"], ["y"])], "identity", [x], [y])
    onnx.save(h.make_model(graph, opset_imports=[h.make_opsetid("", 18)]), str(other))
    with pytest.raises(ModelError, match="not a semlaps LPN"):
        LPNRuntime(other)
    with pytest.raises(ModelError, match="not found"):
        LPNRuntime(tmp_path / "missing.onnx")


def test_eval_2d_prints_the_per_class_table(trained, tmp_path, capsys):
    from semlaps.cli import main

    model = tmp_path / "lpn.onnx"
    export_onnx(load_model(trained / "last.pt"), model, SIZE, slots=2)
    rc = main(["eval-2d", SPEC.format(seed=3), "--model", str(model), "--views", "1", "3", "--every", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    header, *rows = out.strip().splitlines()
    assert header.split() == ["class", "LPN-S", "LPN-M3"]
    assert rows[-3].startswith("mIoU") and len(rows[-3].split()) == 3
    assert any(r.startswith("wall") for r in rows)
    # The LPN-S column is the mIoU of single-view predictions over every 2nd frame.
    from semlaps.evaluation import confusion_matrix, scores

    seq, rt, cm = _tiny(3), LPNRuntime(model, views=1), 0
    for i in range(0, len(seq), 2):
        f = seq[i]
        cm = cm + confusion_matrix(f.labels, rt(f).labels)
    assert float(rows[-3].split()[1]) == pytest.approx(100 * scores(cm).miou, abs=0.051)


def test_the_runtime_does_not_import_torch():
    code = "import sys, semlaps.cli, semlaps.runtime, semlaps.eval2d; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_enet_class_weights_follow_the_label_frequencies(tmp_path, capsys):
    from semlaps.cli import main
    from semlaps.train.lpn import enet_weights, load_class_weights

    counts = np.zeros(21, np.int64)
    counts[[0, 1, 2, 5]] = [1000, 600, 300, 100]
    w = enet_weights(counts)
    p = np.array([0.6, 0.3, 0.1])
    np.testing.assert_allclose(w[[1, 2, 5]], 1 / np.log(1.02 + p), rtol=1e-6)
    assert w[0] == 0 and w[5] > w[2] > w[1]
    out = tmp_path / "w.json"
    assert main(["class-weights", SPEC.format(seed=1), "--every", "4", "--out", str(out)]) == 0
    assert "wall" in capsys.readouterr().out
    weights = load_class_weights(out)
    assert weights.shape == (21,) and weights[0] == 0 and (weights[1:] > 0).all()


def test_backbone_weights_load_from_a_local_file(tmp_path):
    from torchvision.models import mobilenet_v3_small

    net = mobilenet_v3_small(weights=None)
    path = tmp_path / "mnv3s.pth"
    torch.save(net.state_dict(), path)
    model = LPN(LPNConfig(backbone="small"), backbone_weights=path)
    assert torch.equal(model.rgb.stages[0][1].block[0][0].weight, net.features[1].block[0][0].weight)
    # The depth stem averages the RGB stem over its input channels.
    stem = net.features[0][0].weight.mean(dim=1, keepdim=True)
    assert torch.allclose(model.depth.stages[0][0][0].weight, stem)
    with pytest.raises(ValueError, match="not MobileNetV3-Large"):
        LPN(LPNConfig(backbone="large"), backbone_weights=path)


def test_the_shipped_model_runs_on_the_real_hololens_sequence(hololens):
    """Real data (540x360, resized to the model's 320x240): the runtime keeps prior views
    across the walk and returns a distribution per pixel."""
    from semlaps.datasets import open_dataset

    ds = open_dataset(hololens)
    # The camera moves about 8 cm per frame: key-frames every 4 frames, every 2nd frame run.
    rt = LPNRuntime(key_every=4)  # the shipped demo model
    assert rt.name == "lpn-small-rgbd" and rt.views == 3
    used = []
    for i in range(0, 24, 2):
        pred = rt(ds[i])
        used.append(pred.views)
        assert pred.labels.shape == ds[i].depth.shape and pred.probs.shape == (60, 80, 21)
        np.testing.assert_allclose(pred.probs.sum(axis=2), 1.0, atol=1e-4)
    assert used[0] == 1 and max(used) == 3 and rt.resets == 0


def test_one_pixel_depth_gaps_are_filled_for_the_network():
    """The network's depth input: one-pixel gaps take their opposite neighbours' mean
    (exact on a tilted plane), wider holes stay empty."""
    from semlaps import _core

    plane = 1.0 + 0.01 * np.arange(12, dtype=np.float32)[None, :] + 0.02 * np.arange(10, dtype=np.float32)[:, None]
    holed = plane.copy()
    holed[6, 1:-1] = 0.0  # a one-pixel line
    holed[8, 3] = np.nan  # a dot
    holed[1:4, 6:10] = 0.0  # a 4x3 hole
    filled = _core.fill_thin_depth_holes(holed)
    np.testing.assert_allclose(filled[6, 1:-1], plane[6, 1:-1], rtol=1e-6)
    assert filled[8, 3] == pytest.approx(plane[8, 3])
    assert np.all(filled[2, 7:9] == 0.0)  # the middle of the hole
    with pytest.raises(TypeError):
        _core.fill_thin_depth_holes(np.zeros((2, 3, 4), np.float32))


def test_a_registration_moire_in_the_depth_leaves_the_prediction_as_it_was():
    """Real sensors that register depth to colour (the HoloLens in ../shared) leave a
    grid of one-pixel lines without depth. The runtime fills them, so the shipped model
    labels such a frame as it labels the clean one (without the fill: a third of the pixels)."""
    seq = SyntheticSequence(seed=7, frames=40, width=320, height=240, sensor="kinect", kind="office")
    for i in range(0, 40, 8):
        f = seq[i]
        holed = f.depth.copy()
        holed[2::5] = 0.0
        holed[:, 3::7] = 0.0
        clean = LPNRuntime(views=1).step(f.color, f.depth, f.intrinsics, f.pose, i).labels
        moire = LPNRuntime(views=1).step(f.color, holed, f.intrinsics, f.pose, i).labels
        assert (clean == moire).mean() > 0.85, i


def test_the_shipped_model_sees_the_real_floor_as_floor(hololens):
    """On the real HoloLens office the points at floor level (the most common height
    below the median; the vertical is the world axis nearest the cameras' up) are
    labelled floor far more often than before the runtime filled the depth's one-pixel
    gaps (measured 0.32 against 0.09), and more often again with the sequence's
    brightness and contrast matched to the training rooms' (0.58: its frames are far
    darker and harsher than any of them)."""
    from semlaps.classes import CLASS_NAMES
    from semlaps.datasets import open_dataset

    ds = open_dataset(hololens)
    frames = [ds[i] for i in range(0, len(ds), 10)]
    up_seen = -np.mean([f.pose[:3, 1] for f in frames], axis=0)  # the camera's y axis points down
    up = np.zeros(3)
    up[np.argmax(np.abs(up_seen))] = np.sign(up_seen[np.argmax(np.abs(up_seen))])
    heights = []
    for f in frames:
        h, w = f.depth.shape
        v, u = np.mgrid[0:h, 0:w]
        k, z = f.intrinsics, f.depth
        cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], axis=-1)
        heights.append((cam @ f.pose[:3, :3].T + f.pose[:3, 3]) @ up)
    valid = np.concatenate([hh[f.depth > 0] for hh, f in zip(heights, frames, strict=True)])
    counts, edges = np.histogram(valid, bins=np.arange(np.percentile(valid, 1) - 0.2, np.median(valid), 0.02))
    floor = edges[np.argmax(counts)] + 0.01

    def floor_share(tone_match: bool) -> float:
        rt = LPNRuntime(views=1, tone_match=tone_match)
        hits = np.zeros(len(CLASS_NAMES))
        for f, hh in zip(frames, heights, strict=True):
            at_floor = (f.depth > 0) & (np.abs(hh - floor) < 0.08)
            hits += np.bincount(rt(f).labels[at_floor], minlength=len(CLASS_NAMES))
        return float(hits[CLASS_NAMES.index("floor")] / hits.sum())

    as_taken, matched = floor_share(False), floor_share(True)
    assert as_taken > 0.25 and matched > 0.5 and matched > as_taken + 0.15, (as_taken, matched)
