"""SegConvNet (paper, "Segment-Convolutional Network"): convolution over segments and
their K nearest segments, with a kernel computed from view-invariant geometry.

A layer computes, for segment x with neighbours N(x) (self included),
    SF_out(x) = sum_{y in N(x)} W(s_y - s_x, phi_xy) * Phi(SF_in(y))
in PointConv's efficient form: W gives M weights per neighbour, Phi gives C features,
their per-neighbour outer products are summed over N(x) and a linear map takes the
M x C result to the output channels.

Segments come as flat tensors (several scenes concatenated; neighbour indices already
offset): centres (S, 3), unit normals (S, 3), covariances (S, 3, 3), features (S, F)
and neighbours (S, K) with each segment first in its own list.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ..classes import NUM_CLASSES
from ..segments import FEATURES, GRAVITY, PROBS, UP_NORMAL, WORLD

PHI_DIM = 10
_EPS = 1e-9


def pair_features(
    centres: torch.Tensor,
    normals: torch.Tensor,
    covariances: torch.Tensor,
    neighbours: torch.Tensor,
    rows: torch.Tensor | None = None,
) -> torch.Tensor:
    """phi_xy (R, K, 10) for the segments x = `rows` (all by default; `neighbours` holds
    their (R, K) lists) and each neighbour y:
    [n_x.n_y, r^.n_x, r^.n_y, n_y.v, n_y.w, r.n_x, r.(n_y x n_x), |r|, sigma_x, sigma_y]
    with r = s_y - s_x, r^ = r/|r|, (r^, v, w) the orthonormal frame Gram-Schmidt builds
    from r^ and n_x (w = r^ x v), and sigma = sqrt(r^T Sigma r^), the spread of each
    segment along r^. All terms are invariant to rotating and moving the scene.

    Where r = 0 (the segment itself, or a coincident one) r^ is taken as 0, v as n_x and
    w as 0, so the row is [n_x.n_y, 0, 0, n_x.n_y, 0, 0, 0, 0, 0, 0]: finite, no NaN.
    Where n_x is parallel to r^, v is any unit vector perpendicular to r^ (chosen from
    the coordinate axes), so phi stays finite (n_y.v and n_y.w then depend on that choice).
    """
    if rows is not None:
        centres_x, normals_x, covariances_x = centres[rows], normals[rows], covariances[rows]
    else:
        centres_x, normals_x, covariances_x = centres, normals, covariances
    nx = normals_x[:, None, :].expand(-1, neighbours.shape[1], -1)
    ny = normals[neighbours]
    r = centres[neighbours] - centres_x[:, None, :]
    dist = r.norm(dim=-1, keepdim=True)
    has_r = dist > 1e-9
    r_hat = r / dist.clamp(min=_EPS)  # 0 where r = 0
    # v: n_x without its r^ component; if that vanishes, an axis perpendicular to r^.
    v = nx - (nx * r_hat).sum(-1, keepdim=True) * r_hat
    v_norm = v.norm(dim=-1, keepdim=True)
    axis = torch.zeros_like(r_hat)
    axis.scatter_(-1, r_hat.abs().argmin(dim=-1, keepdim=True), 1.0)
    fallback = axis - (axis * r_hat).sum(-1, keepdim=True) * r_hat
    fallback = fallback / fallback.norm(dim=-1, keepdim=True).clamp(min=_EPS)
    v = torch.where(v_norm > 1e-6, v / v_norm.clamp(min=_EPS), fallback)
    v = torch.where(has_r, v, nx)
    w = torch.cross(r_hat, v, dim=-1)  # 0 where r^ = 0

    def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a * b).sum(-1)

    def spread(cov: torch.Tensor) -> torch.Tensor:
        # r^T Sigma r, written out: onnxruntime's Einsum is several times slower.
        q = (r_hat.unsqueeze(-1) * cov * r_hat.unsqueeze(-2)).sum(dim=(-2, -1))
        return q.clamp(min=0.0).sqrt()

    cov_x = covariances_x[:, None]  # broadcast over the neighbours
    cov_y = covariances[neighbours]
    return torch.stack(
        [
            dot(nx, ny),
            dot(r_hat, nx),
            dot(r_hat, ny),
            dot(ny, v),
            dot(ny, w),
            dot(r, nx),
            dot(r, torch.cross(ny, nx, dim=-1)),
            dist[..., 0],
            spread(cov_x),
            spread(cov_y),
        ],
        dim=-1,
    )


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


@dataclass(frozen=True)
class SegConvConfig:
    """The architecture and the paper's ablation switches."""

    # The width of the features it takes (see `semlaps.segments`): mean class probabilities,
    # colour, centre and normal in the world frame, then height and up normal. Models from
    # before the gravity columns take the first 30.
    in_features: int = FEATURES
    channels: int = 64
    layers: int = 3
    kernel_weights: int = 8  # M: W's outputs (its hidden size is 8 as well)
    num_classes: int = NUM_CLASSES
    view_invariant: bool = True  # feed phi to W (else only s_y - s_x)
    directional_variances: bool = True  # keep sigma_x, sigma_y in phi
    geometric_inputs: bool = True  # the 9-D world-frame geometric input features
    # The segment's height above the floor and its normal's up component: the gravity
    # frame, where a floor is low and flat and a wall upright wherever the room stands.
    gravity_inputs: bool = False
    # Of the gravity inputs, the height as well (else only the up normal: upright or flat,
    # but not how high).
    height_input: bool = True
    # At most how far (in logits, per class) the network may move fusion's answer: None
    # for no bound (the prior then enters scaled by a learnt gate). With a bound the prior
    # enters at weight 1, so a label fused with confidence (log-odds over 2 x bound) stays.
    correction_bound: float | None = None

    @property
    def own_inputs(self) -> int:
        """The width of a segment's own inputs: its probabilities and the features chosen."""
        return NUM_CLASSES + 9 * self.geometric_inputs + (1 + self.height_input) * self.gravity_inputs

    @property
    def kernel_inputs(self) -> int:
        phi = PHI_DIM if self.directional_variances else PHI_DIM - 2
        return 3 + (phi if self.view_invariant else 0)


class SegConv(nn.Module):
    """One segment-convolution layer (see the module doc)."""

    def __init__(self, cin: int, cout: int, kernel_inputs: int, m: int = 8, hidden: int = 64):
        super().__init__()
        self.weight_net = _mlp(kernel_inputs, 8, m)
        self.feature_net = _mlp(cin, hidden, hidden)
        self.out = nn.Linear(m * hidden, cout)
        self.norm = nn.LayerNorm(cout)
        # K when it is fixed (set while exporting): the reshapes then have constant
        # shapes, where traced sizes took a Shape-Gather-Unsqueeze-Concat chain each.
        self.fixed_k: int | None = None

    def values(self, features: torch.Tensor) -> torch.Tensor:
        """Phi(SF_in(y)) per segment: what the layer gathers from each neighbour."""
        return self.feature_net(features)

    def combine(self, kernel_in: torch.Tensor, neighbour_values: torch.Tensor) -> torch.Tensor:
        """SF_out(x) from x's kernel inputs (R, K, ·) and its neighbours' values (R, K, C)."""
        # W on the flat (R*K, ·) rows: in ONNX a 2-D linear layer is one Gemm with its bias,
        # a 3-D one a MatMul plus a broadcast Add, which took longer than the product.
        k = self.fixed_k or kernel_in.shape[1]
        d, m = self.weight_net[0].in_features, self.weight_net[-1].out_features
        weights = self.weight_net(kernel_in.reshape(-1, d)).reshape(-1, k, m)  # (R, K, M)
        mixed = torch.matmul(weights.transpose(1, 2), neighbour_values).flatten(1)  # (R, M*C)
        return torch.relu(self.norm(self.out(mixed)))

    def forward(self, features: torch.Tensor, kernel_in: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        return self.combine(kernel_in, self.values(features)[neighbours])


class SegConvNet(nn.Module):
    def __init__(self, config: SegConvConfig | None = None):
        super().__init__()
        self.config = cfg = config or SegConvConfig()
        if cfg.gravity_inputs and cfg.in_features < FEATURES:
            raise ValueError(f"gravity inputs need {FEATURES} input features, not {cfg.in_features}")
        cin = cfg.own_inputs
        layers, c = [], cin
        for _ in range(cfg.layers):
            # Values and outputs share the width: the runtime caches the values (S, channels).
            layers.append(SegConv(c, cfg.channels, cfg.kernel_inputs, cfg.kernel_weights, hidden=cfg.channels))
            c = cfg.channels
        self.layers = nn.ModuleList(layers)
        # The classifier also sees the segment's own inputs, and fusion's log-probabilities
        # (scaled by a learnt gate; at weight 1 under a correction bound) are added to its
        # logits: the network starts from fusion's answer and learns what to correct.
        self.classifier = nn.Linear(c + cin, cfg.num_classes)
        if cfg.correction_bound is not None and not cfg.correction_bound > 0:
            raise ValueError(f"the correction bound must be positive, got {cfg.correction_bound}")
        self.prior_gate = nn.Parameter(torch.ones(()), requires_grad=cfg.correction_bound is None)

    def kernel_inputs(self, centres, normals, covariances, neighbours, rows=None) -> torch.Tensor:
        """W's inputs (R, K, ·) for the segments `rows` (all by default), whose neighbour
        lists `neighbours` holds."""
        own = centres if rows is None else centres[rows]
        rel = centres[neighbours] - own[:, None, :]
        if not self.config.view_invariant:
            return rel
        phi = pair_features(centres, normals, covariances, neighbours, rows)
        if not self.config.directional_variances:
            phi = phi[..., : PHI_DIM - 2]
        return torch.cat([rel, phi], dim=-1)

    def forward(self, features, centres, normals, covariances, neighbours) -> torch.Tensor:
        """Logits (S, classes). `features` (S, in_features): the columns of
        `semlaps.segments.segconv_inputs`, of which the config picks the inputs."""
        self.check(features, covariances, neighbours)
        x = own = self._inputs(features)
        kernel_in = self.kernel_inputs(centres, normals, covariances, neighbours)
        for layer in self.layers:
            x = layer(x, kernel_in, neighbours)
        return self._logits(x, own)

    def update(self, features, kernel_in, neighbours, rows, caches, at=None):
        """The network re-run on part of the segments only, given what an earlier run
        left (exact: equal to `forward` on the current inputs when the caches and
        `rows` are right). `kernel_in` holds the kernel inputs (`kernel_inputs`) of the
        segments rows[L]: the runtime computes them natively (`_core.segconv_kernel_inputs`).

        `rows` holds L + 1 ascending index tensors: rows[0] the segments whose input features
        changed, rows[l] the segments whose layer-l output must be recomputed (those
        with a changed neighbour list, or a neighbour whose geometry or layer-(l-1)
        output changed). `caches` holds, per layer l, the (S, C) values Phi_l of every
        segment from the earlier run (anything for rows that get recomputed). `at[l]`
        gives the positions of rows[l + 1] within rows[L] (found here when not given;
        the ONNX graph takes them as inputs). Returns the logits of rows[L] and the
        updated caches."""
        # kernel_in covers the last (largest) row set; earlier layers take theirs
        # by position: rows[l] lies within rows[L], both ascending.
        last = rows[-1]
        x = self._inputs(features[rows[0]])
        values, out = self.layers[0].values(x), []
        for i, layer in enumerate(self.layers):
            v = caches[i].clone()
            v[rows[i]] = values  # ScatterND in ONNX (index_copy is ScatterElements with an index per value)
            out.append(v)
            r = rows[i + 1]
            where = torch.searchsorted(last, r) if at is None else at[i]
            h = layer.combine(kernel_in[where], v[neighbours[r]])
            if i + 1 < len(self.layers):
                values = self.layers[i + 1].values(h)
        return self._logits(h, self._inputs(features[r])), *out

    def _logits(self, h: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        prior = own[:, : self.config.num_classes].clamp(min=1e-3).log()
        correction = self.classifier(torch.cat([h, own], dim=1))
        bound = self.config.correction_bound
        if bound is not None:
            correction = bound * torch.tanh(correction / bound)
        return correction + self.prior_gate * prior

    def _inputs(self, features: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        parts = [features[:, PROBS]]
        if cfg.geometric_inputs:
            parts.append(features[:, WORLD])
        if cfg.gravity_inputs:
            parts.append(features[:, GRAVITY if cfg.height_input else UP_NORMAL])
        return torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]

    def check(self, features, covariances, neighbours) -> None:
        if features.shape[1] != self.config.in_features:
            raise ValueError(f"expected {self.config.in_features} features per segment, got {features.shape[1]}")
        if neighbours.shape[0] != features.shape[0]:
            raise ValueError(f"{neighbours.shape[0]} neighbour lists for {features.shape[0]} segments")
        if neighbours.numel() and (neighbours.min() < 0 or neighbours.max() >= features.shape[0]):
            raise ValueError("neighbour indices must lie in 0..S-1")
        if not torch.isfinite(covariances).all():
            raise ValueError("segment covariances must be finite")


# The graph's per-segment inputs: the kernel inputs are computed outside it.
GRAPH_INPUTS = ("features", "kernel_inputs", "neighbours")
ONNX_FORMAT = "semlaps-segconv-onnx/2"


class _UpdateStep(nn.Module):
    """`SegConvNet.update` with flat arguments, the form the ONNX graph has."""

    def __init__(self, model: SegConvNet):
        super().__init__()
        self.model = model

    def forward(self, *args):
        n, g = len(self.model.layers), len(GRAPH_INPUTS)
        inputs, rows, at, caches = args[:g], args[g : g + n + 1], args[g + n + 1 : g + 2 * n + 1], args[g + 2 * n + 1 :]
        return self.model.update(*inputs, list(rows), list(caches), list(at))


def onnx_names(layers: int) -> tuple[list[str], list[str]]:
    """Input and output names of the exported graph."""
    inputs = [
        *GRAPH_INPUTS,
        *(f"rows{i}" for i in range(layers + 1)),
        *(f"at{i}" for i in range(layers)),
        *(f"cache{i}" for i in range(layers)),
    ]
    return inputs, ["logits", *(f"values{i}" for i in range(layers))]


def export_onnx(model: SegConvNet, path: str | os.PathLike[str], k: int = 16) -> None:
    """Writes `model`'s update step (`SegConvNet.update`) as ONNX, with dynamic numbers
    of segments and of rows (K is fixed at `k`) and the config in the metadata (key
    `semlaps`). A full run is the update of every row with empty caches. The input
    checks of `forward` are not part of the graph: the runtime makes them."""
    model = model.eval()
    for layer in model.layers:
        layer.fixed_k = k
    try:
        _export_update_step(model, Path(path), k)
    finally:
        for layer in model.layers:
            layer.fixed_k = None


def _export_update_step(model: SegConvNet, path: Path, k: int) -> None:
    from .export import write_onnx

    n = len(model.layers)
    s = max(k, 2)
    centres = torch.rand(s, 3)
    rows = [torch.arange(s) for _ in range(n + 1)]
    neighbours = torch.cdist(centres, centres).argsort(1)[:, :k]
    normals = torch.nn.functional.normalize(torch.randn(s, 3), dim=1)
    with torch.no_grad():
        kernel_in = model.kernel_inputs(centres, normals, torch.eye(3).expand(s, 3, 3) * 0.01, neighbours)
    example = (
        torch.rand(s, model.config.in_features),
        kernel_in,
        neighbours,
        *rows,
        *rows[1:],
        *(torch.zeros(s, layer.feature_net[-1].out_features) for layer in model.layers),
    )
    inputs, outputs = onnx_names(n)
    g = len(GRAPH_INPUTS)
    axes = {name: {0: "segments"} for name in ("features", "neighbours", *inputs[g + 2 * n + 1 :], *outputs[1:])}
    axes["kernel_inputs"] = {0: f"rows{n}"}
    axes.update({f"rows{i}": {0: f"rows{i}"} for i in range(n + 1)})
    axes.update({f"at{i}": {0: f"rows{i + 1}"} for i in range(n)})
    axes["logits"] = {0: f"rows{n}"}
    config = {f: getattr(model.config, f) for f in model.config.__dataclass_fields__}
    write_onnx(
        _UpdateStep(model),
        example,
        Path(path),
        inputs,
        outputs,
        axes,
        {"format": ONNX_FORMAT, "config": config, "k": k, "layers": n, "channels": model.config.channels},
    )
