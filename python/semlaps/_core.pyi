"""Type stubs of the native module (crates/semlaps-py); CI checks them with mypy.stubtest."""

from collections.abc import Sequence
from os import PathLike
from typing import Any, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "IncrementalQpos",
    "McapRgbd",
    "SensFile",
    "SyntheticScene",
    "VoxelMap",
    "__version__",
    "apply_depth_noise",
    "class_planes_to_pixels",
    "fill_thin_depth_holes",
    "felzenszwalb_mesh",
    "felzenszwalb_voxels",
    "supervoxel_mesh",
    "supervoxel_voxels",
    "upsampled_labels",
    "label_components",
    "nearest_points",
    "qpos_mesh",
    "qpos_voxels",
    "segconv_kernel_inputs",
    "segconv_rerun",
    "segment_table_mesh",
    "segment_table_voxels",
    "segmentation_metrics",
    "write_mesh_ply",
]

__version__: str

@final
class SyntheticScene:
    """A procedural furnished room with exact ground truth, fully determined by its seed."""

    def __new__(cls, seed: int, kind: str | None = None, ceiling: bool = True) -> SyntheticScene: ...
    @property
    def seed(self) -> int: ...
    @property
    def kind(self) -> str: ...
    @property
    def size(self) -> tuple[float, float, float]: ...
    def objects(self) -> list[tuple[int, int]]: ...
    def trajectory(self, frames: int, fps: float = 30.0, speed: float = 0.45) -> NDArray[np.float64]: ...
    def render(
        self, pose: NDArray[np.float64], intrinsics: NDArray[np.float64], width: int, height: int
    ) -> dict[str, NDArray[Any]]: ...
    def gt_mesh(self, max_edge: float = 0.02) -> dict[str, NDArray[Any]]: ...
    def write_gt_mesh(self, path: str | PathLike[str], max_edge: float = 0.02) -> None: ...

@final
class VoxelMap:
    """A hashed voxel-block TSDF map with colour and fused class probabilities."""

    def __new__(
        cls,
        voxel_size: float = 0.02,
        truncation_voxels: float = 4.0,
        max_weight: float = 100.0,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        max_blocks: int = 400_000,
        num_classes: int = 21,
    ) -> VoxelMap: ...
    @property
    def voxel_size(self) -> float: ...
    @property
    def truncation(self) -> float: ...
    @property
    def num_classes(self) -> int: ...
    @property
    def block_count(self) -> int: ...
    @property
    def frame_count(self) -> int: ...
    @property
    def revision(self) -> int: ...
    def integrate(
        self,
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        pose: NDArray[np.float64],
        color: NDArray[np.uint8] | None = None,
    ) -> dict[str, Any]: ...
    def fuse(
        self,
        probs: NDArray[np.float32],
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        pose: NDArray[np.float64],
        tolerance: float = 0.05,
        blocks: NDArray[np.int32] | None = None,
    ) -> dict[str, Any]: ...
    def surface(
        self, min_weight: float = 1.0, since: int = 0, blocks: NDArray[np.int32] | None = None
    ) -> dict[str, NDArray[Any]]: ...
    def changed_blocks(self, since: int = 0, neighbours: bool = False) -> NDArray[np.int32]: ...
    def mesh(self, min_weight: float = 1.0) -> dict[str, NDArray[Any]]: ...
    def transfer_labels(self, points: NDArray[np.float32], radius: float = 0.05) -> dict[str, NDArray[Any]]: ...
    def labels_in_view(
        self,
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        pose: NDArray[np.float64],
        segments: IncrementalQpos | None = None,
        segment_classes: NDArray[np.uint8] | None = None,
    ) -> NDArray[np.uint8]: ...
    def save(self, path: str | PathLike[str]) -> None: ...
    @staticmethod
    def load(path: str | PathLike[str]) -> VoxelMap: ...

@final
class IncrementalQpos:
    """QPOS kept up to date with a live map; segment ids are stable."""

    def __new__(
        cls,
        expected_size: float = 60.0,
        merge_rule: str = "global",
        gate: float = 9.0,
        nu: float = 10.0,
        eps: float = 1e-4,
        min_size: int | None = None,
    ) -> IncrementalQpos: ...
    @property
    def segment_count(self) -> int: ...
    @property
    def element_count(self) -> int: ...
    @property
    def updates(self) -> int: ...
    def update(
        self,
        blocks: NDArray[np.int32],
        voxels: NDArray[np.int64],
        centers: NDArray[np.float32],
        normals: NDArray[np.float32],
    ) -> dict[str, NDArray[np.uint32]]: ...
    def update_map(self, map: VoxelMap, since: int, min_weight: float = 2.0) -> dict[str, NDArray[np.uint32]]: ...
    def update_map_and_fuse(
        self,
        map: VoxelMap,
        since: int,
        probs: NDArray[np.float32],
        depth: NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        pose: NDArray[np.float64],
        tolerance: float = 0.05,
        blocks: NDArray[np.int32] | None = None,
        min_weight: float = 2.0,
    ) -> tuple[dict[str, Any], dict[str, Any]]: ...
    def table(self, map: VoxelMap, k: int = 64) -> dict[str, NDArray[Any]]: ...
    def assignments(self, sort: bool = True) -> tuple[NDArray[np.int64], NDArray[np.uint32]]: ...

@final
class McapRgbd:
    """An MCAP log (ROS 2) read as an RGB-D sequence."""

    def __new__(
        cls,
        path: str | PathLike[str],
        color_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        camera_frame: str | None = None,
        tolerance: float = 0.02,
    ) -> McapRgbd: ...
    @property
    def topics(self) -> list[tuple[str, str, int]]: ...
    def __len__(self) -> int: ...
    @property
    def color_topic(self) -> str: ...
    @property
    def depth_topic(self) -> str: ...
    @property
    def warnings(self) -> list[str]: ...
    @property
    def stamps(self) -> list[int]: ...
    @property
    def intrinsics(self) -> NDArray[np.float64]: ...
    def frame(self, i: int) -> dict[str, Any]: ...

@final
class SensFile:
    """ScanNet's .sens sensor stream."""

    def __new__(cls, path: str | PathLike[str]) -> SensFile: ...
    def __len__(self) -> int: ...
    @property
    def warnings(self) -> list[str]: ...
    @property
    def header(self) -> dict[str, Any]: ...
    def pose(self, i: int) -> NDArray[np.float64]: ...
    def frame(self, i: int) -> dict[str, Any]: ...
    def frames(self, indices: Sequence[int], color_size: tuple[int, int] | None = None) -> list[dict[str, Any]]: ...
    def raw(self, i: int) -> tuple[bytes, bytes]: ...

def write_mesh_ply(
    path: str | PathLike[str],
    vertices: NDArray[np.float32],
    faces: NDArray[np.int32],
    colors: NDArray[np.uint8],
    labels: NDArray[np.uint16],
    instances: NDArray[np.uint16] | None = None,
) -> None: ...
def apply_depth_noise(
    depth: NDArray[np.float32], incidence: NDArray[np.float32], sensor: str, seed: int = 0, frame: int = 0
) -> NDArray[np.uint16]: ...
def qpos_mesh(
    vertices: NDArray[np.float32],
    faces: NDArray[np.int32],
    expected_size: float = 60.0,
    merge_rule: str = "global",
    cleanup: bool = True,
    cleanup_passes: int = 10,
    nu: float = 10.0,
    eps: float = 1e-4,
    min_size: int | None = None,
    colors: NDArray[np.uint8] | None = None,
    color_weight: float = 0.5,
) -> NDArray[np.uint32]: ...
def qpos_voxels(
    voxels: NDArray[np.int64],
    centers: NDArray[np.float32],
    normals: NDArray[np.float32],
    expected_size: float = 60.0,
    merge_rule: str = "global",
    cleanup: bool = True,
    cleanup_passes: int = 10,
    nu: float = 10.0,
    eps: float = 1e-4,
    min_size: int | None = None,
    connectivity: int = 26,
    colors: NDArray[np.uint8] | None = None,
    color_weight: float = 0.5,
) -> NDArray[np.uint32]: ...
def felzenszwalb_mesh(
    vertices: NDArray[np.float32], faces: NDArray[np.int32], k: float = 0.01, min_size: int = 20
) -> NDArray[np.uint32]: ...
def felzenszwalb_voxels(
    voxels: NDArray[np.int64],
    centers: NDArray[np.float32],
    normals: NDArray[np.float32],
    k: float = 0.01,
    min_size: int = 20,
    connectivity: int = 26,
) -> NDArray[np.uint32]: ...
def supervoxel_mesh(vertices: NDArray[np.float32], faces: NDArray[np.int32], segments: int) -> NDArray[np.uint32]: ...
def supervoxel_voxels(
    voxels: NDArray[np.int64],
    centers: NDArray[np.float32],
    normals: NDArray[np.float32],
    segments: int,
    connectivity: int = 26,
) -> NDArray[np.uint32]: ...
def class_planes_to_pixels(
    planes: NDArray[np.float32], softmax: bool = False
) -> tuple[NDArray[np.float32], NDArray[np.uint8]]: ...
def upsampled_labels(planes: NDArray[np.float32], height: int, width: int) -> NDArray[np.uint8]: ...
def fill_thin_depth_holes(depth: NDArray[np.float32]) -> NDArray[np.float32]: ...
def nearest_points(
    reference: NDArray[np.float32], queries: NDArray[np.float32], radius: float
) -> tuple[NDArray[np.int64], NDArray[np.float32]]: ...
def segmentation_metrics(
    segments: NDArray[np.uint32], truth: NDArray[np.uint32], classes: NDArray[np.uint32]
) -> dict[str, float]: ...
def label_components(faces: NDArray[np.int32], classes: NDArray[np.uint32]) -> NDArray[np.uint32]: ...
def segment_table_voxels(
    voxels: NDArray[np.int64],
    centers: NDArray[np.float32],
    normals: NDArray[np.float32],
    colors: NDArray[np.uint8],
    segments: NDArray[np.uint32],
    probs: NDArray[np.float32] | None = None,
    k: int = 64,
    connectivity: int = 26,
) -> dict[str, NDArray[Any]]: ...
def segment_table_mesh(
    vertices: NDArray[np.float32],
    faces: NDArray[np.int32],
    colors: NDArray[np.uint8],
    segments: NDArray[np.uint32],
    probs: NDArray[np.float32] | None = None,
    k: int = 64,
) -> dict[str, NDArray[Any]]: ...
def segconv_kernel_inputs(
    centres: NDArray[np.float32],
    normals: NDArray[np.float32],
    covariances: NDArray[np.float32],
    neighbours: NDArray[np.int64],
    rows: NDArray[np.int64],
    view_invariant: bool = True,
    directional_variances: bool = True,
) -> NDArray[np.float32]: ...
def segconv_rerun(
    last: dict[str, NDArray[Any]],
    now: dict[str, NDArray[Any]],
    layers: int,
) -> tuple[NDArray[np.int64], list[NDArray[np.int64]], int]:
    """Which rows an incremental SegConvNet run recomputes. `last` and `now` hold ids
    (S,) int64, features (S, F), centres and normals (S, 3), covariances (S, 3, 3)
    float32 and neighbours (S, K) int64 (`last` may hold no segments). Returns each
    segment's row in the last run (-1: new), `layers` + 1 ascending row lists, and the
    number of segments whose inputs or neighbour list changed."""
