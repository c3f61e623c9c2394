"""Geometry helpers for the tests (independent of the code under test)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def backproject(depth: np.ndarray, k: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid depth pixels and their flat pixel indices."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    valid = depth > 0
    z = depth[valid].astype(np.float64)
    x = (u[valid] - k[0, 2]) / k[0, 0] * z
    y = (v[valid] - k[1, 2]) / k[1, 1] * z
    cam = np.stack([x, y, z, np.ones_like(z)], axis=1)
    return (cam @ pose.T)[:, :3], np.flatnonzero(valid.ravel())


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 4) -> np.ndarray:
    """Distance from each point to the mesh, searched over the faces around its k
    nearest vertices: the plane distance where the point projects inside a face,
    else the distance to the nearest vertex."""
    vertices = vertices.astype(np.float64)
    tree = cKDTree(vertices)
    vdist, vidx = tree.query(points, k=k)
    best = vdist[:, 0].copy()
    # Vertex -> faces adjacency in CSR form.
    flat = faces.ravel()
    order = np.argsort(flat, kind="stable")
    starts = np.searchsorted(flat[order], np.arange(len(vertices) + 1))
    for j in range(k):
        v = vidx[:, j]
        deg = starts[v + 1] - starts[v]
        for s in range(int(deg.max())):
            has = deg > s
            f = order[starts[v[has]] + s] // 3
            a, b, c = (vertices[faces[f, i]] for i in range(3))
            p = points[has]
            n = np.cross(b - a, c - a)
            nn = np.linalg.norm(n, axis=1)
            ok = nn > 1e-12
            n = n / np.where(ok, nn, 1.0)[:, None]
            d = np.einsum("ij,ij->i", p - a, n)
            q = p - d[:, None] * n
            # Inside test by barycentric signs.
            inside = ok
            for e0, e1 in ((a, b), (b, c), (c, a)):
                inside &= np.einsum("ij,ij->i", np.cross(e1 - e0, q - e0), n) >= -1e-9
            cand = np.where(inside, np.abs(d), np.inf)
            best[has] = np.minimum(best[has], cand)
    return best


def rotation_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation matrix (Shepperd's method)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        return ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
    q = np.zeros(3)
    q[i] = 0.25 * s
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    w = (r[k, j] - r[j, k]) / s
    return (q[0], q[1], q[2], w)


def visible_vertices(vertices: np.ndarray, frames: list, tolerance: float = 0.005) -> np.ndarray:
    """Mask of the vertices that some frame sees: they project inside the image with a
    measured depth within `tolerance` of their own (frames: (depth, intrinsics, pose))."""
    seen = np.zeros(len(vertices), bool)
    homo = np.hstack([vertices.astype(np.float64), np.ones((len(vertices), 1))])
    for depth, k, pose in frames:
        cam = (homo @ np.linalg.inv(pose).T)[:, :3]
        z = cam[:, 2]
        ok = z > 0.05
        u = np.round(k[0, 0] * cam[:, 0] / np.where(ok, z, 1) + k[0, 2]).astype(np.int64)
        v = np.round(k[1, 1] * cam[:, 1] / np.where(ok, z, 1) + k[1, 2]).astype(np.int64)
        h, w = depth.shape
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(vertices))
        d[ok] = depth[v[ok], u[ok]]
        seen |= ok & (d > 0) & (np.abs(d - z) < tolerance)
    return seen
