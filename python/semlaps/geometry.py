"""Checks for camera intrinsics and poses, and camera motion, shared by the readers, the
runtime and the pipeline."""

from __future__ import annotations

import numpy as np


def axis_vector(axis: str) -> tuple[float, float, float]:
    """The unit vector of a world axis named 'x', 'y', 'z' (or '+z'), or one of them with
    a minus sign, e.g. '-y'."""
    sign, name = (-1.0, axis[1:]) if axis.startswith("-") else (1.0, axis.lstrip("+"))
    if name not in ("x", "y", "z"):
        raise ValueError(f"an axis must be one of x, y, z, -x, -y, -z; got {axis!r}")
    v = [0.0, 0.0, 0.0]
    v["xyz".index(name)] = sign
    return (v[0], v[1], v[2])


def check_pose(pose: np.ndarray, where: str) -> np.ndarray:
    """Returns `pose` as a 4x4 float64 camera-to-world matrix, or raises ValueError
    naming `where` if it is not finite, not 4x4, or not rigid."""
    m = np.asarray(pose, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"{where}: pose must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"{where}: pose has non-finite entries")
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise ValueError(f"{where}: pose's last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > 1e-4 or np.linalg.det(r) < 0:
        raise ValueError(
            f"{where}: pose is not rigid (rotation deviates from orthonormal by {err:.1e}, det {np.linalg.det(r):.4f})"
        )
    return m


def check_intrinsics(k: np.ndarray, where: str) -> np.ndarray:
    """Returns the 3x3 pinhole matrix from a 3x3 or 4x4 array, or raises ValueError."""
    m = np.asarray(k, dtype=np.float64)
    if m.shape == (4, 4):
        m = m[:3, :3]
    if m.shape != (3, 3):
        raise ValueError(f"{where}: intrinsics must be a 3x3 (or 4x4) matrix, got shape {m.shape}")
    fx, fy = m[0, 0], m[1, 1]
    if not np.isfinite(m).all() or fx <= 0 or fy <= 0:
        raise ValueError(f"{where}: intrinsics must be finite with fx, fy > 0, got\n{m}")
    return m


def scale_intrinsics(k: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of the same camera after resizing the image by (sx, sy), with
    pixel centres at integer coordinates."""
    out = np.array(k, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return out


def quaternion_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion ({qx}, {qy}, {qz}, {qw}) has no direction")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_motion(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """How far a camera moved (metres) and turned (degrees) from pose `a` to pose `b`
    (4x4 camera-to-world)."""
    moved = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
    r = a[:3, :3].T @ b[:3, :3]
    return moved, float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))
