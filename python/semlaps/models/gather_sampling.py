"""An ONNX graph pass: bilinear GridSample nodes rewritten as four row gathers.

The LPN's backward warp samples the prior views' feature maps with `grid_sample`. On
CPU, onnxruntime's GridSample kernel took 7.6 ms to sample the three feature levels of
two prior views (the shapes of the shipped LPN at 320x240). The same bilinear sampling
as Gather on the maps laid out as rows of channels (N*H*W, C), four corners weighted
and summed, took 2.8 ms, side by side on the same inputs. The result agrees to float
rounding (the four products are summed in another order).

Only nodes with mode "bilinear", padding "zeros" and align_corners=1 (what the warp
exports) are rewritten; other GridSample nodes stay as they are.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _rewritable(node: onnx.NodeProto) -> bool:
    if node.op_type != "GridSample" or node.domain not in ("", "ai.onnx"):
        return False
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    mode = attrs.get("mode", b"bilinear")
    return (
        mode in (b"bilinear", b"linear")
        and attrs.get("padding_mode", b"zeros") == b"zeros"
        and attrs.get("align_corners", 0) == 1
    )


class _Builder:
    """Nodes of one rewrite, their value names prefixed by the node they replace."""

    def __init__(self, prefix: str):
        self.prefix, self.nodes = prefix, []

    def __call__(self, op: str, inputs: list[str], **attrs) -> str:
        out = f"{self.prefix}/{op}_{len(self.nodes)}"
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def const(self, value) -> str:
        out = f"{self.prefix}/const_{len(self.nodes)}"
        self.nodes.append(helper.make_node("Constant", [], [out], name=out, value=numpy_helper.from_array(value)))
        return out


def _gather_sampling(node: onnx.NodeProto) -> list[onnx.NodeProto]:
    """Nodes computing `node` (a rewritable GridSample of x (N, C, H, W) at grid
    (N, h, w, 2)) with the same output name."""
    x, grid = node.input[0], node.input[1]
    b = _Builder(node.name or node.output[0])
    i64 = lambda *v: b.const(np.array(v, np.int64))  # noqa: E731
    f32 = lambda v: b.const(np.array(v, np.float32))  # noqa: E731
    one, zero = f32(1.0), f32(0.0)

    shape = b("Shape", [x])
    n, c = b("Gather", [shape, i64(0)]), b("Gather", [shape, i64(1)])  # (1,) each
    h_i, w_i = b("Gather", [shape, b.const(np.int64(2))]), b("Gather", [shape, b.const(np.int64(3))])  # scalars
    h_f, w_f = b("Cast", [h_i], to=TensorProto.FLOAT), b("Cast", [w_i], to=TensorProto.FLOAT)
    last_h, last_w = b("Sub", [h_f, one]), b("Sub", [w_f, one])

    # align_corners=1: -1 and 1 are the centres of the first and last cells.
    half = f32(0.5)
    coords = {}
    for axis, last in ((0, last_w), (1, last_h)):
        g = b("Squeeze", [b("Slice", [grid, i64(axis), i64(axis + 1), i64(3)]), i64(3)])  # (N, h, w)
        coords[axis] = b("Mul", [b("Add", [g, one]), b("Mul", [last, half])])

    # Per axis and corner (lower, upper): the weight, zero outside the map, and the
    # clipped cell index.
    corners = {}
    for axis, last in ((0, last_w), (1, last_h)):
        p = coords[axis]
        lower = b("Floor", [p])
        upper = b("Add", [lower, one])
        frac = b("Sub", [p, lower])
        for k, (cell, weight) in enumerate(((lower, b("Sub", [one, frac])), (upper, frac))):
            inside = b("And", [b("GreaterOrEqual", [cell, zero]), b("LessOrEqual", [cell, last])])
            weight = b("Mul", [weight, b("Cast", [inside], to=TensorProto.FLOAT)])
            index = b("Cast", [b("Clip", [cell, zero, last])], to=TensorProto.INT64)
            corners[axis, k] = (weight, index)

    # Rows (N*H*W, C): each sample's C values are one contiguous row.
    rows = b("Reshape", [b("Transpose", [x], perm=[0, 2, 3, 1]), b("Concat", [i64(-1), c], axis=0)])
    plane = b("Mul", [h_i, w_i])
    start = b("Mul", [b("Range", [b.const(np.int64(0)), b("Squeeze", [n, i64(0)]), b.const(np.int64(1))]), plane])
    start = b("Reshape", [start, i64(-1, 1, 1)])  # first row of each view
    terms = []
    for ky in (0, 1):
        wy, iy = corners[1, ky]
        row_start = b("Add", [start, b("Mul", [iy, w_i])])
        for kx in (0, 1):
            wx, ix = corners[0, kx]
            values = b("Gather", [rows, b("Add", [row_start, ix])], axis=0)  # (N, h, w, C)
            weight = b("Unsqueeze", [b("Mul", [wy, wx]), i64(3)])
            terms.append(b("Mul", [values, weight]))
    total = b("Sum", terms)
    b.nodes.append(helper.make_node("Transpose", [total], [node.output[0]], name=f"{b.prefix}/out", perm=[0, 3, 1, 2]))
    return b.nodes


def _four_dimensional(model: onnx.ModelProto) -> Callable[[str], bool]:
    """Whether a value is known to be 4-D. Up to opset 19 GridSample takes only 4-D
    input; from opset 20 on it also samples volumes, which the rewrite does not cover,
    so there the rank must come from shape inference."""
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < 20:
        return lambda name: True
    inferred = onnx.shape_inference.infer_shapes(model)
    ranks = {
        v.name: len(v.type.tensor_type.shape.dim)
        for v in (*inferred.graph.input, *inferred.graph.value_info)
        if v.type.tensor_type.HasField("shape")
    }
    return lambda name: ranks.get(name) == 4


def replace_grid_samples(model: onnx.ModelProto) -> int:
    """Rewrites the bilinear, zero-padded, align_corners=1 GridSample nodes on 4-D input
    of `model`'s main graph in place; returns how many."""
    nodes, count = [], 0
    four_d = _four_dimensional(model)
    for node in model.graph.node:
        if _rewritable(node) and four_d(node.input[0]):
            nodes.extend(_gather_sampling(node))
            count += 1
        else:
            nodes.append(node)
    if count:
        del model.graph.node[:]
        model.graph.node.extend(nodes)
    return count
