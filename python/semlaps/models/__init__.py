"""The networks (torch): the Latent Prior Network and its re-projection of features
between views, and SegConvNet over segments. Importing this package needs the `train`
extra (torch, torchvision)."""

from .lpn import LPN, LPNConfig
from .segconv import SegConvConfig, SegConvNet, pair_features
from .warp import backward_warp, forward_splat, fuse_views, level_depth, level_intrinsics

__all__ = [
    "LPN",
    "LPNConfig",
    "SegConvConfig",
    "SegConvNet",
    "backward_warp",
    "forward_splat",
    "fuse_views",
    "level_depth",
    "level_intrinsics",
    "pair_features",
]
