"""The semantic voxel map against exact synthetic geometry and labels."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData
from scipy.spatial import cKDTree

from helpers import point_mesh_distance, visible_vertices
from semlaps import _core
from semlaps.classes import NUM_CLASSES, nyu40_to_scannet20
from semlaps.evaluation import confusion_matrix, scores
from semlaps.meshes import write_mesh
from semlaps.synthetic import SyntheticSequence


def one_hot(labels: np.ndarray) -> np.ndarray:
    return np.eye(NUM_CLASSES, dtype=np.float32)[labels]


def build(seq: SyntheticSequence, step: int, labels: bool = True) -> _core.VoxelMap:
    vmap = _core.VoxelMap(voxel_size=0.02)
    for i in range(0, len(seq), step):
        f = seq[i]
        up = vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        assert up["revision"] == vmap.revision and len(up["blocks"]) > 0
        if labels:
            fused = vmap.fuse(one_hot(f.labels), f.depth, f.intrinsics, f.pose)
            assert fused["voxels"] > 1000
    return vmap


@pytest.fixture(scope="module")
def fused(walk):
    vmap = build(walk, 4)
    return vmap, vmap.surface(min_weight=2.0)


def oracle_miou(seq: SyntheticSequence, step: int) -> tuple[float, float]:
    """3D mIoU on the GT mesh vertices the fused frames saw, and the share seen. (The GT
    mesh also holds surfaces no camera can see, e.g. the wall behind a picture.)"""
    vmap = build(seq, step)
    gt = seq.scene.gt_mesh()
    t = vmap.transfer_labels(gt["vertices"], radius=0.05)
    exact = [(r.depth_exact, seq.intrinsics, r.pose) for r in map(seq.render, range(0, len(seq), step))]
    seen = visible_vertices(gt["vertices"], exact)
    truth = nyu40_to_scannet20(gt["labels"])
    s = scores(confusion_matrix(truth[seen], t["labels"][seen].astype(np.int64)))
    return s.miou, seen.mean()


def test_surface_voxels_lie_on_the_gt_mesh(walk, fused):
    _, s = fused
    gt = walk.scene.gt_mesh()
    assert len(s["centers"]) > 20000
    # Zero-crossing estimate: the voxel centre moved along its normal by its signed distance.
    points = s["centers"] - s["sdf"][:, None] * s["normals"]
    d = point_mesh_distance(points.astype(np.float64), gt["vertices"], gt["faces"])
    assert np.median(d) < 0.005, f"median {np.median(d) * 1000:.1f} mm"
    assert np.mean(d < 0.02) > 0.95, "within one voxel"  # measured 0.973


def test_extracted_mesh_is_within_a_voxel_of_the_truth(walk, fused):
    vmap, _ = fused
    mesh = vmap.mesh(min_weight=2.0)
    gt = walk.scene.gt_mesh()
    assert len(mesh["faces"]) > 50000 and mesh["faces"].max() < len(mesh["vertices"])
    to_gt = point_mesh_distance(mesh["vertices"].astype(np.float64), gt["vertices"], gt["faces"])
    # The other half of the Chamfer distance, over the GT the camera saw (near the mesh).
    d_back, _ = cKDTree(mesh["vertices"]).query(gt["vertices"], distance_upper_bound=0.1)
    seen = np.isfinite(d_back)
    chamfer = (to_gt.mean() + d_back[seen].mean()) / 2
    assert np.median(to_gt) < 0.005 and np.mean(to_gt < 0.02) > 0.95
    assert chamfer < 0.02, f"chamfer {chamfer * 1000:.1f} mm"


def test_planar_surfaces_have_true_normals(walk, fused):
    _, s = fused
    sx, sy, _ = walk.scene.size
    gt = walk.scene.gt_mesh()
    c, n = s["centers"], s["normals"]
    # Voxels in the interior of the floor and of the walls: their 16 nearest GT vertices
    # all carry that class (none of a neighbouring object).
    _, idx = cKDTree(gt["vertices"]).query(c, k=16)
    near = gt["labels"][idx]
    floor = (near == 2).all(axis=1)
    wall = (near == 1).all(axis=1)
    # A wall voxel's true normal is the inward normal of the nearest of the four walls.
    dist = np.stack([c[:, 0], sx - c[:, 0], c[:, 1], sy - c[:, 1]], axis=1)
    inward = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)[dist.argmin(axis=1)]
    for name, mask, truth in (("floor", floor, np.array([[0.0, 0, 1]])), ("wall", wall, inward)):
        assert mask.sum() > 1000, name
        cos = np.einsum("ij,ij->i", n[mask], np.broadcast_to(truth, n.shape)[mask])
        angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert np.median(angles) < 3.0 and np.quantile(angles, 0.8) < 5.0, f"{name}: {np.median(angles):.1f} deg"


@pytest.mark.parametrize(("sensor", "floor"), [("exact", 0.95), ("kinect", 0.90)])
def test_oracle_label_fusion_gives_high_3d_miou(sensor, floor):
    seq = SyntheticSequence(seed=21, frames=300, width=320, height=240, sensor=sensor, kind="bedroom")
    miou, seen = oracle_miou(seq, step=6)
    assert seen > 0.3, f"the walk saw {seen:.0%} of the mesh"
    assert miou >= floor, f"{sensor}: mIoU {miou:.3f}"


def test_labelled_mesh_and_surface_carry_the_fused_labels(tmp_path, fused):
    vmap, s = fused
    assert s["probs"].shape == (len(s["voxels"]), NUM_CLASSES)
    np.testing.assert_allclose(s["probs"].sum(axis=1), 1.0, atol=1e-4)
    labelled = s["observations"] > 0
    assert labelled.mean() > 0.9
    assert np.array_equal(s["labels"][labelled], s["probs"][labelled].argmax(axis=1))
    mesh = vmap.mesh(min_weight=2.0)
    assert set(np.unique(mesh["labels"])) >= {1, 2}
    path = write_mesh(tmp_path / "mesh.ply", mesh, color_by="label")
    ply = PlyData.read(str(path))
    assert [p.name for p in ply["vertex"].properties] == ["x", "y", "z", "red", "green", "blue", "alpha", "label"]
    assert ply["vertex"].count == len(mesh["vertices"]) and ply["face"].count == len(mesh["faces"])


def test_incremental_surface_only_returns_changed_blocks(walk):
    vmap = _core.VoxelMap()
    f0, f1 = walk[0], walk[60]
    vmap.integrate(f0.depth, f0.intrinsics, f0.pose)
    rev = vmap.revision
    up = vmap.integrate(f1.depth, f1.intrinsics, f1.pose)
    changed = vmap.surface(since=rev)
    blocks = {tuple(b) for b in up["blocks"]}
    assert {tuple(v // 8) for v in changed["voxels"]} <= blocks
    assert 0 < len(changed["voxels"]) < len(vmap.surface()["voxels"])
    fused = vmap.fuse(one_hot(f1.labels), f1.depth, f1.intrinsics, f1.pose)
    after = vmap.surface(since=up["revision"])
    assert {tuple(v // 8) for v in after["voxels"]} <= {tuple(b) for b in fused["blocks"]}
    # Told where to look (the blocks integration changed), fusion labels the same voxels.
    hinted = vmap.fuse(one_hot(f1.labels), f1.depth, f1.intrinsics, f1.pose, blocks=up["blocks"])
    assert {tuple(b) for b in hinted["blocks"]} <= blocks
    assert abs(hinted["voxels"] - fused["voxels"]) <= fused["voxels"] // 100


def test_save_and_load_round_trip_and_refuse_damaged_files(tmp_path, fused):
    vmap, s = fused
    path = tmp_path / "room.semlaps-map"
    vmap.save(path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name], "no temporary file left"
    back = _core.VoxelMap.load(path)
    assert (back.block_count, back.revision, back.voxel_size) == (vmap.block_count, vmap.revision, vmap.voxel_size)
    s2 = back.surface(min_weight=2.0)
    for key in s:
        np.testing.assert_array_equal(s[key], s2[key])
    data = path.read_bytes()
    (tmp_path / "cut").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="checksum"):
        _core.VoxelMap.load(tmp_path / "cut")
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 1
    (tmp_path / "flipped").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupted"):
        _core.VoxelMap.load(tmp_path / "flipped")
    (tmp_path / "other").write_bytes(b"hello world, not a map")
    with pytest.raises(ValueError, match="not a semlaps map"):
        _core.VoxelMap.load(tmp_path / "other")
    with pytest.raises(OSError):
        _core.VoxelMap.load(tmp_path / "missing")


def test_hololens_sequence_gives_a_floor(hololens):
    from semlaps.datasets import open_dataset

    ds = open_dataset(hololens)
    vmap = _core.VoxelMap(voxel_size=0.03)
    downs = []
    for i in range(0, len(ds), 2):
        f = ds[i]
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
        downs.append(f.pose[:3, 1])  # camera y axis: image "down"
    s = vmap.surface(min_weight=2.0)
    assert len(s["centers"]) > 5000
    # The floor: the largest set of surface voxels sharing one normal and one height,
    # with that normal pointing against the cameras' "down" and the cameras above it.
    down = np.mean(downs, axis=0)
    down /= np.linalg.norm(down)
    # The cameras look down a little, so refine "up" from the normals that roughly agree.
    up = s["normals"][s["normals"] @ -down > np.cos(np.radians(30))].mean(axis=0)
    up /= np.linalg.norm(up)
    up_like = s["normals"] @ up > np.cos(np.radians(10))
    heights = s["centers"][up_like] @ up
    hist, edges = np.histogram(heights, bins=np.arange(heights.min(), heights.max() + 0.05, 0.05))
    k = hist.argmax()
    floor = (heights >= edges[k]) & (heights < edges[k + 1])
    assert floor.sum() > 0.05 * len(s["centers"]), "a large horizontal surface"
    camera_heights = np.array([ds[i].pose[:3, 3] @ up for i in range(0, len(ds), 10)])
    floor_height = np.median(heights[floor])
    assert np.all(camera_heights - floor_height > 1.0), "the cameras are well above the floor"
    assert heights.min() > floor_height - 0.1, "nothing horizontal lies below the floor"


def test_bad_input_is_refused_and_changes_nothing(walk):
    vmap = _core.VoxelMap()
    f = walk[0]
    with pytest.raises(ValueError, match="no valid pixel"):
        vmap.integrate(np.zeros_like(f.depth), f.intrinsics, f.pose)
    bad = f.pose.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="not rigid"):
        vmap.integrate(f.depth, f.intrinsics, bad)
    with pytest.raises(ValueError, match="colour must have shape"):
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color[:10])
    with pytest.raises(TypeError):
        vmap.integrate(f.depth.astype(np.float64), f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="max_blocks"):
        _core.VoxelMap(max_blocks=5).integrate(f.depth, f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="voxel_size"):
        _core.VoxelMap(voxel_size=0.0)
    assert vmap.block_count == 0 and vmap.frame_count == 0 and vmap.revision == 0
    vmap.integrate(f.depth, f.intrinsics, f.pose)
    probs = one_hot(f.labels)
    with pytest.raises(ValueError, match="3 classes, the map has 21"):
        vmap.fuse(probs[..., :3].copy(), f.depth, f.intrinsics, f.pose)
    nan = probs.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        vmap.fuse(nan, f.depth, f.intrinsics, f.pose)
    with pytest.raises(ValueError, match="tolerance"):
        vmap.fuse(probs, f.depth, f.intrinsics, f.pose, tolerance=0.0)
    with pytest.raises(ValueError, match=r"shape \(B, 3\)"):
        vmap.fuse(probs, f.depth, f.intrinsics, f.pose, blocks=np.zeros((4, 2), np.int32))
    with pytest.raises(ValueError, match="radius"):
        vmap.transfer_labels(np.zeros((3, 3), np.float32), radius=-1.0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        vmap.transfer_labels(np.zeros((3, 2), np.float32))
    assert vmap.revision == 1


def test_strided_arrays_integrate_like_contiguous_ones(walk):
    f = walk[10]
    # Every other row and column of a twice-as-large image: a non-contiguous view.
    big = np.zeros((2 * f.depth.shape[0], 2 * f.depth.shape[1]), np.float32)
    big[::2, ::2] = f.depth
    view = big[::2, ::2]
    assert not view.flags.c_contiguous
    a, b = _core.VoxelMap(), _core.VoxelMap()
    a.integrate(f.depth, f.intrinsics, f.pose)
    b.integrate(view, f.intrinsics, f.pose)
    sa, sb = a.surface(), b.surface()
    np.testing.assert_array_equal(sa["voxels"], sb["voxels"])
    np.testing.assert_array_equal(sa["sdf"], sb["sdf"])


def test_maps_built_in_other_threads_equal_one_built_in_the_main_thread(walk):
    """The importing thread works in the native thread pool (see join_the_thread_pool in
    crates/semlaps-py): calls from other threads, two at once here, must still finish,
    with the same result."""
    import threading

    def build_into(out: dict, key: str) -> None:
        vmap = _core.VoxelMap()
        for i in (0, 8, 16):
            f = walk[i]
            vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
            vmap.fuse(one_hot(f.labels), f.depth, f.intrinsics, f.pose)
        out[key] = vmap.surface()

    results: dict = {}
    build_into(results, "main")
    workers = [threading.Thread(target=build_into, args=(results, f"thread {n}"), daemon=True) for n in range(2)]
    for t in workers:
        t.start()
    for t in workers:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in workers), "a native call from another thread did not finish"
    for key in ("thread 0", "thread 1"):
        for name in ("voxels", "sdf", "probs"):
            np.testing.assert_array_equal(results[key][name], results["main"][name])


def _surface_size(seq: SyntheticSequence, queue) -> None:
    vmap = _core.VoxelMap()
    for i in range(0, 12, 4):
        f = seq[i]
        vmap.integrate(f.depth, f.intrinsics, f.pose, f.color)
    queue.put(len(vmap.surface()["voxels"]))


def test_a_process_forked_after_mapping_maps_too(walk):
    """A forked child (e.g. a torch DataLoader worker) inherits the native thread pool
    but not its threads. With the parent's thread a worker, the child's parallel calls run
    on that thread; a pool of only spawned threads left the child waiting forever."""
    import multiprocessing
    import os

    if os.environ.get("RAYON_NUM_THREADS") == "1":
        pytest.skip("a one-thread pool is rayon's own, whose thread a fork leaves behind")
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    _surface_size(walk, queue)
    here = queue.get(timeout=60)
    child = ctx.Process(target=_surface_size, args=(walk, queue))
    child.start()
    child.join(timeout=120)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0, "the forked child did not finish mapping"
    assert queue.get(timeout=10) == here


def test_class_planes_become_pixels_as_numpy_would_make_them():
    scores = np.random.default_rng(1).random((21, 30, 40), dtype=np.float32)
    scores[3, 0, 0] = scores[5, 0, 0] = 2.0  # a tie: the first class wins, as with argmax
    for planes in (scores, np.asfortranarray(scores)):  # contiguous or not
        probs, labels = _core.class_planes_to_pixels(planes)
        assert probs.shape == (30, 40, 21) and probs.flags.c_contiguous
        assert np.array_equal(probs, scores.transpose(1, 2, 0))
        assert labels.dtype == np.uint8 and np.array_equal(labels, scores.argmax(axis=0))
    with pytest.raises(TypeError):
        _core.class_planes_to_pixels(scores.astype(np.float64))


def test_upsampled_labels_are_those_of_the_scores_upsampled_as_torch_does():
    """The labels of a net's stride-4 scores at the frame's size: the arg-max of the scores
    upsampled bilinearly with half-pixel centres (torch's align_corners=False), by a whole
    factor or not; bad sizes are refused with a clear error."""
    scores = np.random.default_rng(2).standard_normal((21, 15, 20)).astype(np.float32)

    def bilinear(n_in: int, n_out: int) -> np.ndarray:
        """(n_out, n_in) interpolation weights of one axis."""
        at = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, None)
        first = np.minimum(np.floor(at).astype(int), n_in - 1)
        w = np.zeros((n_out, n_in))
        np.add.at(w, (np.arange(n_out), first), 1 - (at - first))
        np.add.at(w, (np.arange(n_out), np.minimum(first + 1, n_in - 1)), at - first)
        return w

    for h, w in ((60, 80), (45, 67)):
        up = np.einsum("yi,cij,xj->cyx", bilinear(15, h), scores.astype(np.float64), bilinear(20, w))
        labels = _core.upsampled_labels(scores, h, w)
        assert labels.shape == (h, w) and labels.dtype == np.uint8
        top2 = np.sort(up, axis=0)[-2:]
        clear = top2[1] - top2[0] > 1e-4  # near ties may fall either way in float32
        assert clear.mean() > 0.95 and np.array_equal(labels[clear], up.argmax(axis=0)[clear])
    with pytest.raises(ValueError, match="cannot upsample"):
        _core.upsampled_labels(scores, 0, 80)
