"""QPOS and its baselines (Felzenszwalb, supervoxels) on voxel maps and meshes of synthetic rooms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from semlaps import _core
from semlaps.classes import nyu40_to_scannet20
from semlaps.mapping import integrate_sequence, oracle_labeller
from semlaps.segments import map_segments
from semlaps.synthetic import SyntheticSequence


def living_room(seed: int):
    """Surface voxels of a Kinect-noise map of a synthetic living room (QPOS's positional
    arguments), the GT instance and class of each, and their colours."""
    seq = SyntheticSequence(seed=seed, frames=121, width=320, height=240, sensor="kinect", kind="living")
    s = integrate_sequence(seq, every=4).surface(min_weight=2.0)
    gt = seq.scene.gt_mesh()
    _, idx = cKDTree(gt["vertices"]).query(s["centers"])
    truth = gt["instances"][idx].astype(np.uint32)
    classes = nyu40_to_scannet20(gt["labels"][idx]).astype(np.uint32)
    return (s["voxels"], s["centers"], s["normals"]), truth, classes, s["colors"]


@pytest.fixture(scope="module")
def room():
    return living_room(11)


@pytest.fixture(scope="module")
def rooms(room):
    return [room, *(living_room(seed) for seed in (12, 13, 14))]


def felzenszwalb_at(args, target, truth, classes):
    """The Felzenszwalb result (k, min_size searched) with a segment count within 5 % of
    `target` and the lowest USE + OSE: the baseline at its best for that count."""
    best = None
    for k in (1e-4, 1e-3, 1e-2):
        lo, hi = 1, 200
        while lo < hi:  # segment count falls as min_size grows
            mid = (lo + hi) // 2
            if _core.felzenszwalb_voxels(*args, k=k, min_size=mid).max() + 1 > target:
                lo = mid + 1
            else:
                hi = mid
        for ms in {max(lo - 1, 1), lo}:
            m = _core.segmentation_metrics(_core.felzenszwalb_voxels(*args, k=k, min_size=ms), truth, classes)
            if abs(m["segments"] / target - 1) <= 0.05 and (
                best is None or m["use"] + m["ose"] < best["use"] + best["ose"]
            ):
                best = m
    assert best is not None, "no Felzenszwalb setting matched the segment count"
    return best


def test_qpos_segments_have_the_expected_size_and_keep_to_objects(room):
    args, truth, classes, _ = room
    for rule in ("global", "local"):
        seg = _core.qpos_voxels(*args, merge_rule=rule)
        m = _core.segmentation_metrics(seg, truth, classes)
        assert 45 <= m["mean_size"] <= 90, f"{rule}: mean size {m['mean_size']:.1f} (expected 60)"
        assert m["mismatch"] < 0.03, f"{rule}: {m['mismatch']:.3f}"
        assert np.array_equal(seg, _core.qpos_voxels(*args, merge_rule=rule)), "deterministic"
        assert seg.max() + 1 == m["segments"] == len(np.unique(seg))


def test_qpos_against_felzenszwalb_at_equal_segment_count(rooms):
    # Four living rooms, against the best Felzenszwalb setting at the same segment count;
    # QPOS weighs the voxel colours too (Felzenszwalb's rule has no place for them).
    # Measured (USE / OSE): QPOS 0.142 / 0.014, 0.334 / 0.033, 0.275 / 0.038, 0.213 / 0.023;
    # Felzenszwalb 0.221 / 0.019, 0.525 / 0.043, 0.363 / 0.041, 0.301 / 0.035. QPOS has
    # the lower USE in every room. The OSE differs room by room: here QPOS is lower in all
    # four, but in six other rooms (seeds 21-26, five kinds) in four, mean 0.018 against
    # Felzenszwalb's 0.022 (without the colours: in two, 0.025), and the order of the
    # elements alone moves a room's OSE by tenths of a point (see the colour test); so
    # only the mean is held to a bound.
    q_use, q_ose, fh_use, fh_ose = [], [], [], []
    for args, truth, classes, colors in rooms:
        q = _core.segmentation_metrics(_core.qpos_voxels(*args, colors=colors), truth, classes)
        fh = felzenszwalb_at(args, q["segments"], truth, classes)
        assert q["use"] < fh["use"], (q, fh)
        assert q["std_size"] < 0.5 * fh["std_size"], "QPOS segments are far more uniform in size"
        q_use.append(q["use"]), q_ose.append(q["ose"]), fh_use.append(fh["use"]), fh_ose.append(fh["ose"])
    assert np.mean(q_use) < 0.8 * np.mean(fh_use), (q_use, fh_use)
    assert np.mean(q_ose) < np.mean(fh_ose), (q_ose, fh_ose)


def test_repeated_clean_up_passes_improve_on_one(rooms):
    # Measured, mean over the four rooms: one pass USE 0.259 / OSE 0.039, up to ten
    # (the default) 0.245 / 0.030; six other rooms 0.248 / 0.027 against 0.219 / 0.025.
    one, many = [], []
    for args, truth, classes, _ in rooms:
        one.append(_core.segmentation_metrics(_core.qpos_voxels(*args, cleanup_passes=1), truth, classes))
        many.append(_core.segmentation_metrics(_core.qpos_voxels(*args), truth, classes))
    for key in ("use", "ose"):
        assert np.mean([m[key] for m in many]) < 0.97 * np.mean([m[key] for m in one]), (key, one, many)
    # No pass at all is no clean-up.
    args = rooms[0][0]
    assert np.array_equal(_core.qpos_voxels(*args, cleanup_passes=0), _core.qpos_voxels(*args, cleanup=False))


def test_colours_in_the_clean_up_lower_the_over_segmentation_error(room):
    # Thin objects nearly flush with a wall (pictures, doors) differ from it more in colour
    # than in shape. Which of two equal-weight edges merges first depends on the order of
    # the elements, and that alone moves a room's OSE by 0.1-1.4 points (standard
    # deviation over orders): so the elements are taken in four orders. Measured on this
    # room (USE / OSE, means over the four): 0.168 / 0.021 on geometry alone, 0.154 /
    # 0.017 with the colours. Over twelve orders of ten rooms the mean OSE fell from
    # 0.0256 to 0.0234 and the USE from 0.233 to 0.230; the OSE fell in five rooms (by
    # 0.6-0.9 points in three) and stayed within the spread of the orders in five.
    args, truth, classes, colors = room
    plain, colored = [], []
    for seed in (None, 1, 2, 3):
        o = np.arange(len(truth)) if seed is None else np.random.default_rng(seed).permutation(len(truth))
        a = tuple(x[o] for x in args)
        plain.append(_core.segmentation_metrics(_core.qpos_voxels(*a), truth[o], classes[o]))
        colored.append(_core.segmentation_metrics(_core.qpos_voxels(*a, colors=colors[o]), truth[o], classes[o]))
    mean = lambda ms, key: np.mean([m[key] for m in ms])  # noqa: E731
    assert mean(colored, "ose") < 0.9 * mean(plain, "ose"), (plain, colored)
    assert mean(colored, "use") < mean(plain, "use"), (plain, colored)
    # A weight of zero is geometry alone; colours of the wrong shape are refused.
    assert np.array_equal(_core.qpos_voxels(*args, colors=colors, color_weight=0.0), _core.qpos_voxels(*args))
    with pytest.raises(ValueError, match="one row per element"):
        _core.qpos_voxels(*args, colors=colors[:-1])
    with pytest.raises(ValueError, match="colors must have shape"):
        _core.qpos_voxels(*args, colors=colors[:, :2])
    with pytest.raises(ValueError, match="color_weight"):
        _core.qpos_voxels(*args, colors=colors, color_weight=-1.0)


def test_qpos_against_the_supervoxel_baseline_at_equal_segment_count(room):
    # Measured on this living room: QPOS (with the colours) USE 0.142 and OSE 0.014,
    # supervoxels (Lin et al.) 0.187 and 0.027. Over ten rooms QPOS has the lower OSE in
    # every one and the lower USE in seven (not in living rooms 12 and 22, nor kitchen 24;
    # without the colours in eight).
    args, truth, classes, colors = room
    q = _core.segmentation_metrics(_core.qpos_voxels(*args, colors=colors), truth, classes)
    sv_labels = _core.supervoxel_voxels(*args, segments=int(q["segments"]))
    sv = _core.segmentation_metrics(sv_labels, truth, classes)
    assert sv["segments"] == q["segments"], "the baseline reaches the requested count exactly"
    assert q["ose"] < 0.8 * sv["ose"] and q["mismatch"] < sv["mismatch"], (q, sv)
    assert q["use"] < sv["use"], (q, sv)
    assert np.array_equal(sv_labels, _core.supervoxel_voxels(*args, segments=int(q["segments"])))


def test_clean_synthetic_mesh_is_segmented_without_crossing_objects():
    gt = _core.SyntheticScene(3, "office", False).gt_mesh(0.04)
    truth = gt["instances"].astype(np.uint32)
    classes = nyu40_to_scannet20(gt["labels"]).astype(np.uint32)
    seg = _core.qpos_mesh(gt["vertices"], gt["faces"])
    m = _core.segmentation_metrics(seg, truth, classes)
    assert m["ose"] < 0.005 and m["use"] < 0.05, m
    assert 50 <= m["mean_size"] <= 120


def test_bad_inputs_are_refused():
    v = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="beyond"):
        _core.qpos_mesh(v, np.array([[0, 1, 5]], np.int32))
    with pytest.raises(ValueError, match="non-negative"):
        _core.qpos_mesh(v, np.array([[0, 1, -1]], np.int32))
    with pytest.raises(ValueError, match="merge_rule"):
        _core.qpos_mesh(v, np.array([[0, 1, 2]], np.int32), merge_rule="greedy")
    with pytest.raises(ValueError, match="finite"):
        _core.qpos_mesh(np.full((3, 3), np.nan, np.float32), np.array([[0, 1, 2]], np.int32))
    with pytest.raises(ValueError, match="listed twice"):
        _core.qpos_voxels(np.zeros((2, 3), np.int64), v[:2], v[:2])
    with pytest.raises(ValueError, match="cleanup_passes must be a count"):
        _core.qpos_voxels(np.zeros((1, 3), np.int64), v[:1], v[:1], cleanup_passes=-1)
    with pytest.raises(ValueError, match="min_size must be a count"):
        _core.qpos_mesh(v, np.array([[0, 1, 2]], np.int32), min_size=-5)
    with pytest.raises(ValueError, match="connectivity"):
        _core.qpos_voxels(np.zeros((1, 3), np.int64), v[:1], v[:1], connectivity=8)
    assert len(_core.qpos_voxels(np.zeros((0, 3), np.int64), v[:0], v[:0])) == 0
    # NaN normals are allowed (documented): such elements just weigh 1 on every edge.
    seg = _core.qpos_voxels(np.array([[0, 0, 0], [1, 0, 0]]), v[:2], np.full((2, 3), np.nan, np.float32))
    assert len(seg) == 2
    with pytest.raises(ValueError, match="one entry per element"):
        _core.segmentation_metrics(np.zeros(3, np.uint32), np.zeros(2, np.uint32), np.zeros(3, np.uint32))


def test_segment_table_matches_a_recomputation(room):
    (voxels, centers, normals), truth, classes, _ = room
    seg = _core.qpos_voxels(voxels, centers, normals)
    colors = np.random.default_rng(1).integers(0, 256, size=(len(seg), 3), dtype=np.uint8)
    probs = np.random.default_rng(2).dirichlet(np.ones(21), size=len(seg)).astype(np.float32)
    t = _core.segment_table_voxels(voxels, centers, normals, colors, seg, probs, k=16)
    s = seg.max() + 1
    assert t["counts"].sum() == len(seg) and t["knn"].shape == (s, 16)
    for j in (0, s // 2, s - 1):
        members = seg == j
        p = centers[members].astype(np.float64)
        np.testing.assert_allclose(t["centroids"][j], p.mean(axis=0), atol=1e-5)
        np.testing.assert_allclose(t["covariances"][j], np.cov(p.T, bias=True), atol=1e-6)
        np.testing.assert_allclose(t["colors"][j], colors[members].mean(axis=0), rtol=1e-5)
        np.testing.assert_allclose(t["probs"][j], probs[members].mean(axis=0), atol=1e-5)
        n = normals[members].sum(axis=0)
        np.testing.assert_allclose(t["normals"][j], n / np.linalg.norm(n), atol=1e-5)
    # Self first, then the nearest others by centroid distance.
    assert np.array_equal(t["knn"][:, 0], np.arange(s))
    d = np.linalg.norm(t["centroids"][t["knn"]] - t["centroids"][:, None], axis=2)
    assert (np.diff(d, axis=1) >= -1e-6).all()
    brute = np.argsort(np.linalg.norm(t["centroids"] - t["centroids"][5], axis=1), kind="stable")[:16]
    assert set(brute) == set(t["knn"][5])
    a, b = t["adjacency"].T
    assert (a < b).all() and len(t["adjacency"]) > s
    with pytest.raises(ValueError, match="segments"):
        _core.segment_table_voxels(voxels, centers, normals, colors, seg, k=int(s) + 1)


def test_incremental_qpos_follows_the_map_with_stable_ids_and_exact_change_lists():
    # The room of the `room` fixture, mapped frame by frame. (At 160x120 the incremental
    # OSE came out 16 % above batch: 0.029 against 0.025.)
    seq = SyntheticSequence(seed=11, frames=121, width=320, height=240, sensor="kinect", kind="living")
    vmap, inc = _core.VoxelMap(), _core.IncrementalQpos()
    twin = _core.IncrementalQpos()  # fed by update_map: the same in one call
    members: dict[int, set] = {}
    for i in range(0, len(seq), 4):
        f = seq[i]
        rev = vmap.revision
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        blocks = vmap.changed_blocks(rev, neighbours=True)
        s = vmap.surface(min_weight=2.0, blocks=blocks)
        ch = inc.update(blocks, s["voxels"], s["centers"], s["normals"])
        ch_twin = twin.update_map(vmap, rev, min_weight=2.0)
        assert all(np.array_equal(ch[key], ch_twin[key]) for key in ch)
        vox, seg = inc.assignments()
        assert all(np.array_equal(a, b) for a, b in zip((vox, seg), twin.assignments(), strict=True))
        now: dict[int, set] = {}
        for v, sid in zip(map(tuple, vox), seg.tolist(), strict=True):
            now.setdefault(sid, set()).add(v)
        assert set(ch["created"].tolist()) == now.keys() - members.keys()
        assert set(ch["removed"].tolist()) == members.keys() - now.keys()
        moved = {sid for sid in now.keys() & members.keys() if now[sid] != members[sid]}
        assert moved <= set(ch["changed"].tolist()), "every segment whose members changed is reported"
        members = now
    with pytest.raises(ValueError, match="min_weight"):
        twin.update_map(vmap, 0, min_weight=float("nan"))
    assert twin.element_count == inc.element_count  # the refused call changed nothing
    # The tracked elements are exactly the map's surface voxels.
    final = vmap.surface(min_weight=2.0)
    vox, seg = inc.assignments()
    order = np.lexsort(final["voxels"].T[::-1])
    assert np.array_equal(vox, final["voxels"][order])
    # And the incremental result is as good as batch QPOS on the final map (within 10 %).
    gt = seq.scene.gt_mesh()
    _, idx = cKDTree(gt["vertices"]).query(final["centers"][order])
    truth = gt["instances"][idx].astype(np.uint32)
    classes = nyu40_to_scannet20(gt["labels"][idx]).astype(np.uint32)
    mi = _core.segmentation_metrics(seg, truth, classes)
    # Against batch QPOS with its defaults (up to ten clean-up passes, where an update
    # runs one): 0.163 / 0.020 here, against the incremental 0.166 / 0.016. (`python
    # benches/qpos.py --rooms` compares the two over 30 rooms.)
    batch = _core.qpos_voxels(vox, final["centers"][order], final["normals"][order])
    mb = _core.segmentation_metrics(batch, truth, classes)
    assert mi["use"] <= 1.1 * mb["use"] and mi["ose"] <= 1.1 * mb["ose"], (mi, mb)
    assert 0.75 * mb["mean_size"] <= mi["mean_size"] <= 1.25 * mb["mean_size"]


def test_updating_while_fusing_equals_fusing_then_updating():
    seq = SyntheticSequence(seed=3, frames=13, width=160, height=120, sensor="kinect", kind="office")
    one, two = _core.VoxelMap(), _core.VoxelMap()
    q_one, q_two = _core.IncrementalQpos(expected_size=20.0), _core.IncrementalQpos(expected_size=20.0)
    for i in range(0, len(seq), 3):
        f = seq[i]
        rev = one.revision
        blocks = one.integrate(f.depth, f.intrinsics, f.pose, f.color)["blocks"]
        two.integrate(f.depth, f.intrinsics, f.pose, f.color)
        probs = oracle_labeller(f)
        fused = one.fuse(probs, f.depth, f.intrinsics, f.pose, 0.05, blocks=blocks)
        changes = q_one.update_map(one, rev)
        ch, fu = q_two.update_map_and_fuse(two, rev, probs, f.depth, f.intrinsics, f.pose, 0.05, blocks=blocks)
        assert ch["ms"] > 0 and fu["ms"] > 0
        assert all(np.array_equal(changes[key], ch[key]) for key in changes)
        assert fused["voxels"] == fu["voxels"] > 0 and np.array_equal(fused["blocks"], fu["blocks"])
    assert all(np.array_equal(a, b) for a, b in zip(q_one.assignments(), q_two.assignments(), strict=True))
    s1, s2 = one.surface(), two.surface()
    assert np.array_equal(s1["probs"], s2["probs"]) and np.array_equal(s1["voxels"], s2["voxels"])
    # Probabilities fusion refuses are refused before the segments change.
    elements, revision = q_two.element_count, two.revision
    f = seq[12]
    with pytest.raises(ValueError, match="classes"):
        q_two.update_map_and_fuse(two, 0, probs[..., :5].copy(), f.depth, f.intrinsics, f.pose)
    assert (q_two.element_count, q_two.updates, two.revision) == (elements, q_one.updates, revision)


def test_segment_snapshot_reads_its_voxels_lazily_and_refuses_once_stale():
    seq = SyntheticSequence(seed=3, frames=9, width=160, height=120, sensor="exact", kind="office")
    vmap, inc = _core.VoxelMap(), _core.IncrementalQpos(expected_size=20.0)
    for i in range(0, 8, 2):
        rev = vmap.revision
        f = seq[i]
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        inc.update_map(vmap, rev)
    snap = map_segments(vmap, inc, k=8)
    stale = map_segments(vmap, inc, k=8)
    vox, seg = inc.assignments(sort=False)
    assert np.array_equal(snap.voxels, vox)
    assert np.array_equal(snap.ids[snap.voxel_segment], seg)
    assert np.allclose(snap.centers, (vox + 0.5) * vmap.voxel_size)
    rev = vmap.revision
    f = seq[8]
    vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
    inc.update_map(vmap, rev)
    assert np.array_equal(snap.voxels, vox), "a snapshot read before the update keeps its voxels"
    with pytest.raises(RuntimeError, match="changed after this snapshot"):
        _ = stale.voxel_segment
