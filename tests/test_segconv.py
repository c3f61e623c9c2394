"""SegConvNet: the pair features phi_xy against hand-computed values and under rotation,
the network's shapes, ablations, training and bad inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="SegConvNet needs the train extra (torch)")

from semlaps.models.segconv import SegConvConfig, SegConvNet, pair_features  # noqa: E402
from semlaps.segments import FEATURES  # noqa: E402


def test_pair_features_match_hand_computed_values():
    centres = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    cov = torch.stack([torch.diag(torch.tensor([4.0, 1.0, 1.0])), torch.diag(torch.tensor([0.25, 1.0, 9.0]))])
    phi = pair_features(centres, normals, cov, torch.tensor([[0, 1], [1, 0]]))
    s2 = math.sqrt(2.0)
    # x = 0, y = 1: r = (1, 0, 1), r^ = r/sqrt2, v = (-1, 0, 1)/sqrt2, w = r^ x v = (0, -1, 0).
    expected = [0.0, 1 / s2, 0.0, 0.0, -1.0, 1.0, 1.0, s2, math.sqrt(2.5), math.sqrt(4.625)]
    torch.testing.assert_close(phi[0, 1], torch.tensor(expected), atol=1e-6, rtol=0)
    # The segment itself: finite, by the documented convention.
    torch.testing.assert_close(phi[0, 0], torch.tensor([1.0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0]))
    assert torch.isfinite(phi).all()


def _random_segments(n: int, k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(n, 3, generator=g, dtype=torch.float64) * 4
    normals = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
    a = torch.randn(n, 3, 3, generator=g, dtype=torch.float64) * 0.1
    cov = a @ a.transpose(1, 2)
    d = torch.cdist(centres, centres)
    neighbours = d.argsort(dim=1)[:, :k]  # self first (distance 0)
    return centres, normals, cov, neighbours


def test_pair_features_do_not_change_when_the_scene_rotates_and_moves():
    centres, normals, cov, nb = _random_segments(50, 8)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)))
    rot = q * torch.sign(torch.det(q))  # a proper rotation
    moved = pair_features(centres @ rot.T + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), normals @ rot.T,
                          rot @ cov @ rot.T, nb)  # fmt: skip
    torch.testing.assert_close(moved, pair_features(centres, normals, cov, nb), atol=1e-9, rtol=1e-9)
    # Parallel n_x and r^ (a degenerate frame) stay finite.
    c = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    n = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    assert torch.isfinite(pair_features(c, n, torch.zeros(2, 3, 3), torch.tensor([[0, 1], [1, 0]]))).all()


@pytest.mark.parametrize(
    "config",
    [SegConvConfig(), SegConvConfig(directional_variances=False), SegConvConfig(view_invariant=False)],
    ids=["full", "no-sigma", "no-vi"],
)
def test_native_kernel_inputs_equal_torch(config):
    """The runtime computes the weight-net's inputs in Rust; training computes them in
    torch. Degenerate pairs included: coincident centres, a normal along the offset."""
    from semlaps import _core

    centres, normals, cov, nb = _random_segments(200, 16, seed=4)
    centres[5] = centres[7]
    normals[9] = torch.nn.functional.normalize(centres[nb[9, 1]] - centres[9], dim=0)
    rows = torch.arange(0, 200, 3)
    c, n, s = centres.float(), normals.float(), cov.float()
    want = SegConvNet(config).kernel_inputs(c, n, s, nb[rows], rows).numpy()
    got = _core.segconv_kernel_inputs(c.numpy(), n.numpy(), s.numpy(), nb.numpy(), rows.numpy(),
                                      config.view_invariant, config.directional_variances)  # fmt: skip
    assert got.shape == want.shape == (len(rows), 16, config.kernel_inputs)
    # f32 rounding, amplified where n_x is nearly along the offset (v is then normalised
    # from a short vector): measured 2.7e-5 at worst here.
    assert abs(got - want).max() < 1e-4
    # Arrays that are not C-contiguous are read as well (copied), to the same values.
    strided = [np.asfortranarray(a.numpy()) for a in (c, n, s)]
    again = _core.segconv_kernel_inputs(*strided, nb.numpy(), rows.numpy(),
                                        config.view_invariant, config.directional_variances)  # fmt: skip
    assert np.array_equal(again, got)
    with pytest.raises(ValueError, match="out of range"):
        _core.segconv_kernel_inputs(c.numpy(), n.numpy(), s.numpy(), nb.numpy() + 200, rows.numpy())


@pytest.mark.parametrize(
    "config",
    [
        SegConvConfig(),
        SegConvConfig(view_invariant=False),
        SegConvConfig(directional_variances=False),
        SegConvConfig(geometric_inputs=False),
        SegConvConfig(geometric_inputs=False, gravity_inputs=True),
    ],
    ids=["full", "no-vi", "no-sigma", "no-geometry", "gravity"],
)
def test_segconvnet_predicts_each_segment(config):
    centres, normals, cov, nb = _random_segments(40, 16)
    features = torch.rand(40, config.in_features)
    net = SegConvNet(config)
    logits = net(features, centres.float(), normals.float(), cov.float(), nb)
    assert logits.shape == (40, 21) and torch.isfinite(logits).all()
    logits.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_a_few_steps_learn_labels_from_geometry():
    """Horizontal segments are floor (2), vertical ones wall (1): learnable from normals."""
    centres, normals, cov, nb = _random_segments(200, 16, seed=5)
    vertical = normals[:, 2].abs() < 0.7
    labels = torch.where(vertical, torch.tensor(1), torch.tensor(2))
    torch.manual_seed(0)
    features = torch.cat(
        [torch.full((200, 21), 1 / 21), torch.rand(200, 3), centres, normals, torch.zeros(200, 2)], dim=1
    )
    features = features.float()
    net = SegConvNet()
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    args = (features, centres.float(), normals.float(), cov.float(), nb)
    losses = []
    # 150 steps were marginal: some initialisations (e.g. torch.manual_seed(2), or the
    # same seed on another torch build) stopped at 84 %; by 300 steps every seed tried is at 100 %.
    for _ in range(300):
        loss = torch.nn.functional.cross_entropy(net(*args), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0], losses[::30]
    assert (net(*args).argmax(1) == labels).float().mean() > 0.9


def test_bad_inputs_are_refused():
    centres, normals, cov, nb = _random_segments(10, 4)
    net = SegConvNet()
    f = torch.rand(10, FEATURES)
    c, n, s = centres.float(), normals.float(), cov.float()
    with pytest.raises(ValueError, match="neighbour indices"):
        net(f, c, n, s, nb + 10)
    bad = s.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        net(f, c, n, bad, nb)
    with pytest.raises(ValueError, match="features per segment"):
        net(f[:, :20], c, n, s, nb)


def test_segconvnet_runs_on_the_segments_of_a_real_map():
    import numpy as np

    from semlaps import _core
    from semlaps.mapping import integrate_sequence, oracle_labeller
    from semlaps.segments import segconv_inputs
    from semlaps.synthetic import SyntheticSequence

    seq = SyntheticSequence(seed=3, frames=20, width=160, height=120, sensor="kinect")
    s = integrate_sequence(seq, labeller=oracle_labeller, every=2).surface(min_weight=2.0)
    seg = _core.qpos_voxels(s["voxels"], s["centers"], s["normals"])
    table = _core.segment_table_voxels(s["voxels"], s["centers"], s["normals"], s["colors"], seg, s["probs"], k=16)
    x = segconv_inputs(table)
    assert x["features"].shape == (seg.max() + 1, FEATURES)
    np.testing.assert_allclose(x["features"][:, :21].sum(axis=1), 1.0, atol=1e-4)
    assert (x["neighbours"][:, 0] == np.arange(len(x["neighbours"]))).all()
    names = ("features", "centres", "normals", "covariances", "neighbours")
    logits = SegConvNet()(*(torch.from_numpy(x[k]) for k in names))
    assert logits.shape == (seg.max() + 1, 21) and torch.isfinite(logits).all()
    # More neighbours than segments is refused by the table, with the counts.
    with pytest.raises(ValueError, match="neighbours asked for"):
        _core.segment_table_voxels(s["voxels"], s["centers"], s["normals"], s["colors"], seg, k=10_000)


def test_onnx_export_matches_torch_for_any_number_of_segments(tmp_path):
    import numpy as np

    from semlaps.models.segconv import export_onnx
    from semlaps.runtime.segconv import SegConvRuntime

    net = SegConvNet().eval()
    path = tmp_path / "segconv.onnx"
    export_onnx(net, path, k=16)
    rt = SegConvRuntime(path)
    for n in (20, 300):
        c, nrm, cov, nb = _random_segments(n, 16, seed=n)
        x = {
            "features": np.random.default_rng(n).random((n, FEATURES), dtype=np.float32),
            "centres": c.float().numpy(),
            "normals": nrm.float().numpy(),
            "covariances": cov.float().numpy(),
            "neighbours": nb.numpy(),
        }
        with torch.no_grad():
            names = ("features", "centres", "normals", "covariances", "neighbours")
            expected = torch.softmax(net(*(torch.from_numpy(x[k]) for k in names)), dim=1).numpy()
        assert np.abs(rt(x) - expected).max() < 1e-4
    x["neighbours"] = x["neighbours"][:, :8]
    with pytest.raises(ValueError, match="K = 16"):
        rt(x)
    empty = {k: v[:0] for k, v in x.items()}
    with pytest.raises(ValueError, match="no segments"):
        rt(empty)


def test_exports_of_another_format_are_refused(tmp_path):
    """An export from before the graph took native kernel inputs (format
    semlaps-segconv-onnx) is refused with a message, not run with wrong inputs."""
    import json

    import onnx

    from semlaps.runtime import ModelError
    from semlaps.runtime.segconv import DEFAULT_MODEL, SegConvRuntime

    model = onnx.load(DEFAULT_MODEL)
    entry = next(p for p in model.metadata_props if p.key == "semlaps")
    meta = json.loads(entry.value)
    assert meta["format"] == "semlaps-segconv-onnx/2"
    meta["format"] = "semlaps-segconv-onnx"
    entry.value = json.dumps(meta)
    onnx.save(model, tmp_path / "old.onnx")
    with pytest.raises(ModelError, match="older version"):
        SegConvRuntime(tmp_path / "old.onnx")


def _inputs(n: int, k: int, seed: int):
    import numpy as np

    c, nrm, cov, nb = _random_segments(n, k, seed=seed)
    return {
        "features": np.random.default_rng(seed).random((n, FEATURES), dtype=np.float32),
        "centres": c.float().numpy(),
        "normals": nrm.float().numpy(),
        "covariances": cov.float().numpy(),
        "neighbours": nb.numpy(),
    }


def _knn(centres, k):
    import numpy as np

    d = ((centres[:, None] - centres[None]) ** 2).sum(-1)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


@pytest.mark.parametrize("channels", [64, 16])
def test_incremental_inference_equals_a_full_run_and_recomputes_only_what_changed(tmp_path, channels):
    import numpy as np

    from semlaps.models.segconv import export_onnx
    from semlaps.runtime.segconv import IncrementalSegConv, SegConvRuntime

    torch.manual_seed(0)
    export_onnx(SegConvNet(SegConvConfig(channels=channels)).eval(), tmp_path / "m.onnx", k=8)
    rt = SegConvRuntime(tmp_path / "m.onnx")
    x = _inputs(400, 8, seed=1)
    x["centres"] *= 5  # a sparser scene: neighbourhoods stay local
    x["neighbours"] = _knn(x["centres"], 8)
    ids = np.arange(400) * 7 + 3
    inc = IncrementalSegConv(rt)
    np.testing.assert_allclose(inc.update(ids, x), rt(x), atol=1e-6)
    assert inc.last.recomputed == 400

    # New input features of 3 segments: only their 3-hop neighbourhood is re-run.
    x["features"][[5, 100, 250]] += 0.2
    np.testing.assert_allclose(inc.update(ids, x), rt(x), atol=1e-6)
    assert inc.last.changed == 3 and 3 < inc.last.recomputed < 200

    # A segment moves (new geometry, new neighbour lists), one disappears, one appears,
    # and the rows come in another order.
    x["centres"][10] += 0.5
    keep = np.r_[0:20, 21:400]
    new = _inputs(1, 8, seed=9)
    y = {k: np.concatenate([x[k][keep], new[k]]) for k in ("features", "centres", "normals", "covariances")}
    new_ids = np.r_[ids[keep], 99_999]
    order = np.random.default_rng(2).permutation(len(new_ids))
    y = {k: v[order] for k, v in y.items()}
    y["neighbours"] = _knn(y["centres"], 8)
    np.testing.assert_allclose(inc.update(new_ids[order], y), rt(y), atol=1e-6)

    # Nothing changed: nothing re-run, same answer.
    before = inc.update(new_ids[order], y)
    assert inc.last.recomputed == 0
    np.testing.assert_allclose(before, rt(y), atol=1e-6)

    with pytest.raises(ValueError, match="appears twice"):
        inc.update(np.zeros(len(new_ids), np.int64), y)
    # The refused call changed nothing.
    np.testing.assert_allclose(inc.update(new_ids[order], y), before)
    assert inc.last.recomputed == 0


def test_rerun_rows_refuse_bad_inputs_with_a_clear_message():
    import numpy as np

    from semlaps import _core

    x = _inputs(20, 4, seed=3)
    x["neighbours"] = np.ascontiguousarray(_knn(x["centres"], 4))
    now = {**x, "ids": np.arange(20, dtype=np.int64)}
    empty = {k: v[:0] for k, v in now.items()}
    old, rows, changed = _core.segconv_rerun(empty, now, 2)
    assert (old == -1).all() and changed == 20 and [len(r) for r in rows] == [20, 20, 20]
    old, rows, changed = _core.segconv_rerun(now, now, 2)
    assert (old == np.arange(20)).all() and changed == 0 and all(len(r) == 0 for r in rows)
    with pytest.raises(ValueError, match="float32"):
        _core.segconv_rerun(empty, {**now, "features": now["features"].astype(np.float64)}, 2)
    with pytest.raises(ValueError, match="lack"):
        _core.segconv_rerun(empty, {k: v for k, v in now.items() if k != "normals"}, 2)
    with pytest.raises(ValueError, match="C-contiguous"):
        _core.segconv_rerun(empty, {**now, "centres": np.asfortranarray(now["centres"])}, 2)
    with pytest.raises(ValueError, match="features and neighbours"):
        _core.segconv_rerun(now, {**now, "features": now["features"][:, :10].copy()}, 2)


def test_rotation_augmentation_moves_everything_alike_and_keeps_phi():
    import numpy as np

    from semlaps.train.segconv import XYZ, rotate_scene

    x = _inputs(60, 6, seed=4)
    x["features"][:, XYZ] = x["centres"]
    x["labels"] = np.zeros(60, np.int64)
    shift = np.array([1.0, -0.5, 0.0], np.float32)
    y = rotate_scene(x, 0.7, shift)
    np.testing.assert_allclose(y["features"][:, XYZ], y["centres"], atol=1e-5)
    np.testing.assert_allclose(y["centres"][:, 2], x["centres"][:, 2] + shift[2], atol=1e-5)  # z stays up
    np.testing.assert_allclose(np.linalg.norm(y["normals"], axis=1), 1.0, atol=1e-5)
    phi = [
        pair_features(*(torch.from_numpy(s[k]) for k in ("centres", "normals", "covariances", "neighbours")))
        for s in (x, y)
    ]
    torch.testing.assert_close(phi[0], phi[1], atol=1e-4, rtol=1e-4)


def test_gravity_columns_are_the_height_above_the_floor_and_the_up_normal():
    import numpy as np

    from semlaps.segments import FloorTracker, floor_height, gravity_columns

    # A room with -y up: ten floor segments at y = 1.5, a table top at 0.75, two walls,
    # and one stray upward segment below the floor (noise), which must not move it.
    up = (0.0, -1.0, 0.0)
    centres = np.array([[x, 1.5, 0.0] for x in range(10)] + [[0, 0.75, 1], [3, 0.5, 2], [3, 1.0, 2], [1, 1.9, 0]])
    normals = np.array([[0, -1, 0]] * 11 + [[1, 0, 0], [0, 0, -1]] + [[0, -1, 0]], np.float32)
    counts = np.array([60] * 10 + [50, 60, 60, 1])
    g = gravity_columns(centres, normals, counts, up)
    np.testing.assert_allclose(g[:, 0], [0.0] * 10 + [0.75, 1.0, 0.5, -0.4], atol=1e-6)
    np.testing.assert_allclose(g[:, 1], [1.0] * 11 + [0.0, 0.0, 1.0])
    assert floor_height(centres @ np.array(up), normals @ np.array(up), counts) == pytest.approx(-1.5)
    # Nothing faces up: the lowest segment.
    assert floor_height(np.array([0.3, -0.2]), np.array([0.0, -1.0]), np.array([5, 5])) == pytest.approx(-0.2)
    # A tracked floor moves only by more than its tolerance.
    floor = FloorTracker(tolerance=0.05)
    heights, up_normals = centres @ np.array(up), normals @ np.array(up)
    assert floor.update(up, heights, up_normals, counts) == pytest.approx(-1.5)
    assert floor.update(up, heights + 0.03, up_normals, counts) == pytest.approx(-1.5)
    assert floor.update(up, heights + 0.08, up_normals, counts) == pytest.approx(-1.42)
    # Within the tolerance of the tracked floor (1.46 m against 1.42 m down): it stays.
    lowered = gravity_columns(centres - [0.0, 0.04, 0.0], normals, counts, up, floor)
    np.testing.assert_allclose(lowered[:10, 0], -0.04, atol=1e-6)
    # Another up direction starts afresh, however near its estimate (1.40 against 1.42).
    assert floor.update((0.0, 0.0, 1.0), heights + 0.1, up_normals, counts) == pytest.approx(-1.4)


def test_each_variant_reads_only_its_own_input_columns():
    from semlaps.segments import HEIGHT, UP_NORMAL, WORLD

    centres, normals, cov, nb = _random_segments(30, 8)
    geometry = (centres.float(), normals.float(), cov.float(), nb)
    f = torch.rand(30, FEATURES)
    world, height, up = f.clone(), f.clone(), f.clone()
    world[:, WORLD] += 1.0
    height[:, HEIGHT] += 1.0
    up[:, UP_NORMAL] += 1.0
    torch.manual_seed(0)
    for config, reads in (
        (SegConvConfig(), (True, False, False)),
        (SegConvConfig(geometric_inputs=False), (False, False, False)),
        (SegConvConfig(geometric_inputs=False, gravity_inputs=True), (False, True, True)),
        (SegConvConfig(geometric_inputs=False, gravity_inputs=True, height_input=False), (False, False, True)),
    ):
        net = SegConvNet(config).eval()
        with torch.no_grad():
            base = net(f, *geometry)
            read = tuple(not torch.allclose(net(x, *geometry), base) for x in (world, height, up))
        assert read == reads, config
    with pytest.raises(ValueError, match="gravity inputs need"):
        SegConvNet(SegConvConfig(in_features=30, gravity_inputs=True))


def test_a_model_of_fewer_columns_takes_their_prefix_and_ignores_the_rest(tmp_path):
    """Models exported before the gravity columns (30 features, as the first shipped
    SegConvNet) run on today's wider features, and a change beyond their columns re-runs
    nothing."""
    import numpy as np

    from semlaps.models.segconv import export_onnx
    from semlaps.runtime.segconv import IncrementalSegConv, SegConvRuntime

    torch.manual_seed(0)
    export_onnx(SegConvNet(SegConvConfig(in_features=30)).eval(), tmp_path / "m.onnx", k=8)
    rt = SegConvRuntime(tmp_path / "m.onnx")
    x = _inputs(120, 8, seed=2)
    x["neighbours"] = _knn(x["centres"], 8)
    narrow = dict(x, features=np.ascontiguousarray(x["features"][:, :30]))
    np.testing.assert_allclose(rt(x), rt(narrow), atol=1e-7)
    inc = IncrementalSegConv(rt)
    ids = np.arange(120)
    inc.update(ids, x)
    x["features"][:, 30:] += 1.0
    np.testing.assert_allclose(inc.update(ids, x), rt(narrow), atol=1e-6)
    assert inc.last.recomputed == 0
    with pytest.raises(ValueError, match="or wider"):
        rt(dict(x, features=np.ascontiguousarray(x["features"][:, :20])))


def test_incremental_runs_ignore_changes_in_columns_the_model_does_not_read(tmp_path):
    """A segment whose colour alone changed is not re-run by a model of probabilities
    (as the shipped one), nor by a gravity model; a change in what it reads is."""
    import numpy as np

    from semlaps.models.segconv import export_onnx
    from semlaps.runtime.segconv import IncrementalSegConv, SegConvRuntime
    from semlaps.segments import GRAVITY, HEIGHT, PROBS, UP_NORMAL, WORLD

    torch.manual_seed(0)
    x = _inputs(120, 8, seed=3)
    x["neighbours"] = _knn(x["centres"], 8)
    ids = np.arange(120)
    for name, config, unread, read in (
        ("probs", SegConvConfig(in_features=30, geometric_inputs=False), WORLD, PROBS),
        ("gravity", SegConvConfig(geometric_inputs=False, gravity_inputs=True), WORLD, GRAVITY),
        ("up", SegConvConfig(geometric_inputs=False, gravity_inputs=True, height_input=False), HEIGHT, UP_NORMAL),
        ("world", SegConvConfig(), GRAVITY, WORLD),
    ):
        export_onnx(SegConvNet(config).eval(), tmp_path / f"{name}.onnx", k=8)
        rt = SegConvRuntime(tmp_path / f"{name}.onnx")
        inc = IncrementalSegConv(rt)
        inc.update(ids, x)
        y = {k: v.copy() for k, v in x.items()}
        y["features"][:5, unread] += 0.5
        np.testing.assert_allclose(inc.update(ids, y), rt(x), atol=1e-6)
        assert inc.last.recomputed == 0, name
        y["features"][:5, read] += 0.5
        np.testing.assert_allclose(inc.update(ids, y), rt(y), atol=1e-6)
        assert inc.last.changed == 5 and inc.last.recomputed > 5, name


def test_a_correction_bound_keeps_labels_fused_with_confidence():
    """With a bound B the network moves each class logit by at most B: a segment whose
    fused log-odds exceed 2B keeps its label however hard the network pulls, a less
    certain one follows the network; without a bound both follow it."""
    from semlaps.classes import NUM_CLASSES

    centres, normals, cov, nb = _random_segments(2, 2)
    f = torch.zeros(2, FEATURES)
    # Segment 0: 0.999 class 1 (log-odds 6.9 over class 2); segment 1: 0.7 / 0.3 (0.85).
    f[0, 1], f[0, 2] = 0.999, 0.001
    f[1, 1], f[1, 2] = 0.7, 0.3
    for bound, expected in ((2.5, [1, 2]), (None, [2, 2])):
        net = SegConvNet(SegConvConfig(geometric_inputs=False, correction_bound=bound)).eval()
        with torch.no_grad():
            net.classifier.weight.zero_()
            net.classifier.bias.fill_(-100.0)
            net.classifier.bias[2] = 100.0  # the network calls everything class 2
            logits = net(f, centres.float(), normals.float(), cov.float(), nb)
        assert logits.argmax(1).tolist() == expected, bound
        if bound is not None:
            prior = f[:, :NUM_CLASSES].clamp(min=1e-3).log()
            assert (logits - prior).abs().max() <= bound + 1e-5
    with pytest.raises(ValueError, match="positive"):
        SegConvNet(SegConvConfig(correction_bound=0.0))
