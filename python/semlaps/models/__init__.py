"""The networks (torch): the Latent Prior Network and its re-projection of features
between views. Importing this package needs the `train` extra (torch, torchvision)."""

from .lpn import LPN, LPNConfig
from .warp import backward_warp, forward_splat, fuse_views, level_depth, level_intrinsics

__all__ = ["LPN", "LPNConfig", "backward_warp", "forward_splat", "fuse_views", "level_depth", "level_intrinsics"]
