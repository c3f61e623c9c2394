"""A headless picture of a labelled mesh (`semlaps render`): an oblique orthographic
view from above, the vertices splatted into a z-buffer and shaded by their normals,
with a legend of the classes present. numpy and Pillow only.

Splatting vertices (3 x 3 pixels each, at a pixel about the vertex spacing) instead of
rasterising triangles keeps it short and fast, and leaves no holes on a map mesh whose
vertices lie a voxel apart.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from .classes import CLASS_NAMES, colorize
from .geometry import axis_vector


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals."""
    v = vertices.astype(np.float64)
    a, b, c = (v[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    out = np.zeros_like(v)
    for i in range(3):
        np.add.at(out, faces[:, i], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def to_z_up(vertices: np.ndarray, up: str) -> np.ndarray:
    """The points in a right-handed frame whose z is the world's `up` axis
    ('x', 'y', 'z', or one of them with a minus sign)."""
    z = np.array(axis_vector(up))
    x = np.roll(np.abs(z), 1)  # the next axis after up's
    frame = np.stack([x, np.cross(z, x), z])  # rows: the new x, y, z in world coordinates
    return np.asarray(vertices, np.float64) @ frame.T


def view_axes(azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) of a camera looking down at `elevation` from `azimuth` (z up)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    forward = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward), forward


def render(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    width: int = 1200,
    azimuth: float = -60.0,
    elevation: float = 55.0,
    clip_height: float | None = 2.0,
    up: str = "z",
) -> np.ndarray:
    """(H, W, 3) uint8 picture of the mesh. Vertices higher than `clip_height` metres
    above the floor (the 1st percentile of height) are left out, so a ceiling does not
    hide the room; None keeps everything. `up` names the world's vertical axis."""
    if len(vertices) == 0:
        raise ValueError("the mesh has no vertices")
    v = to_z_up(vertices, up)
    normals = vertex_normals(v, np.asarray(faces, np.int64)) if len(faces) else np.zeros_like(v)
    keep = np.ones(len(v), bool)
    if clip_height is not None:
        keep = v[:, 2] <= np.percentile(v[:, 2], 1) + clip_height
    v, normals, colors = v[keep], normals[keep], np.asarray(colors)[keep]
    right, up, forward = view_axes(azimuth, elevation)
    x, y, depth = v @ right, v @ up, v @ forward
    spacing = np.median(np.linalg.norm(np.diff(v[: min(len(v), 20000)], axis=0), axis=1)) if len(v) > 1 else 0.02
    pixel = max((x.max() - x.min()) / (width - 20), 0.7 * min(spacing, 0.05), 1e-6)
    w = int(math.ceil((x.max() - x.min()) / pixel)) + 20
    h = int(math.ceil((y.max() - y.min()) / pixel)) + 20
    u = ((x - x.min()) / pixel).astype(np.int64) + 10
    r = ((y.max() - y) / pixel).astype(np.int64) + 10
    shade = 0.35 + 0.65 * np.abs((normals * forward).sum(axis=1))
    lit = np.clip(colors * shade[:, None], 0, 255).astype(np.uint8)
    # 3 x 3 splats; per pixel the point nearest the camera wins.
    du, dv = np.meshgrid([-1, 0, 1], [-1, 0, 1])
    pu = np.clip((u[:, None] + du.ravel()).ravel(), 0, w - 1)
    pv = np.clip((r[:, None] + dv.ravel()).ravel(), 0, h - 1)
    pix = pv * w + pu
    z = np.repeat(depth, 9)
    order = np.lexsort((z, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    image = np.full((h * w, 3), 255, np.uint8)
    image[pix[first]] = np.repeat(lit, 9, axis=0)[first]
    return image.reshape(h, w, 3)


def legend(image: np.ndarray, labels: np.ndarray) -> Image.Image:
    """The picture with a column listing the classes present (by vertex count)."""
    present = [c for c in np.argsort(-np.bincount(labels, minlength=len(CLASS_NAMES))) if c > 0 and (labels == c).any()]
    pic = Image.fromarray(image)
    row = 18
    out = Image.new("RGB", (pic.width + 170, max(pic.height, row * len(present) + 20)), "white")
    out.paste(pic, (0, 0))
    draw = ImageDraw.Draw(out)
    for i, c in enumerate(present):
        y = 10 + i * row
        colour = tuple(int(x) for x in colorize(np.array([c]))[0])
        draw.rectangle((pic.width + 10, y, pic.width + 24, y + 12), fill=colour)
        draw.text((pic.width + 30, y), CLASS_NAMES[c], fill="black")
    return out
