"""The pose network: colour (PSPNet) + geometry (EdgeConv) fusion, anchor rotation head, vector field.

Forward, per instance b of a batch (model/inference/crops.py builds the inputs):
    rgb B x 3 x S x S, points B x N x 3 [m], choose B x N, obj_idx B
    -> quats B x A x 4 (w first, anchor-composed), sigma B x A in (0, 1),
       directions B x N x 3 unit vectors from each point towards the centre.

Rotation: per anchor i, a deviation dq_i (raw 4-vector plus identity, normalised)
composed on the left, R_i = dR_i @ anchor_i (the paper's equation). Translation:
per-point unit vectors, voted by voting_cuda.ransac_vote. Every head has rows per
object class; the instance's class row is read out (method.md).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from .anchors import rotation_anchors
from .backbone import ColorConfig, PSPNet
from .rotations import quaternion_multiply, quaternion_to_matrix


@dataclass(frozen=True)
class PoseNetConfig:
    n_objects: int = 1
    n_anchors: int = 60  # 12, 24 or 60
    n_points: int = 500
    crop_size: int = 160  # resized square crop side, divisible by 8
    k: int = 16  # EdgeConv neighbours, self included
    # Centred xyz are multiplied by this before EdgeConv: objects span centimetres, and in
    # raw metres the geometry features start out nearly constant (measured: 0.15% spread
    # between differently rotated instances), so rotation is learned far more slowly.
    geometry_scale: float = 10.0
    color: ColorConfig = field(default_factory=ColorConfig)
    edge: tuple[int, int, int] = (64, 64, 128)  # e1, e2 (geo64), e3
    color_fuse: tuple[int, int] = (64, 128)  # colour 32 -> 64 -> 128
    trunk: tuple[int, int] = (256, 1024)  # per branch: fused -> 256 -> 1024, avg-pooled
    head: tuple[int, int, int] = (512, 256, 128)
    rotation: str = "anchors"  # or "regression": one quaternion, no anchors (ablation baseline)
    shared_global: bool = False  # ablation: rotation reads the translation branch's global feature


PAPER = PoseNetConfig()
LITE = PoseNetConfig(
    n_points=256,
    crop_size=64,
    color=ColorConfig(widths=(16, 32, 64, 128), psp_channels=32, psp_out=128, decoder=(64, 32, 32), out_channels=32),
    edge=(32, 32, 64),
    color_fuse=(32, 64),
    trunk=(128, 256),
    head=(128, 64, 64),
)
CONFIGS = {"paper": PAPER, "lite": LITE}


class PoseOutput(NamedTuple):
    quats: torch.Tensor  # B x A x 4, w first, R_i = dR_i @ anchor_i
    sigma: torch.Tensor  # B x A, predicted normalised ShapeMatch error
    sigma_logits: torch.Tensor  # B x A, sigma = sigmoid(sigma_logits)
    directions: torch.Tensor  # B x N x 3, unit


class Prediction(NamedTuple):
    R: torch.Tensor  # B x 3 x 3 rotation of the chosen anchor
    anchor: torch.Tensor  # B int64, argmin sigma
    sigma: torch.Tensor  # B x A
    directions: torch.Tensor  # B x N x 3
    quats: torch.Tensor | None = None  # B x A x 4, every anchor's rotation (w, x, y, z)


def knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """B x N x 3 -> B x N x k neighbour indices by xyz distance; each point is its own first neighbour.

    Wrap-padded clouds repeat points; exact duplicates of a point are pushed to the back
    of its neighbour list, or a small cloud would see only copies (every edge zero).
    """
    k = min(k, points.shape[1])
    d = torch.cdist(points, points, compute_mode="donot_use_mm_for_euclid_dist")  # copies at exactly 0
    N = points.shape[1]
    dup = (d == 0) & ~torch.eye(N, dtype=torch.bool, device=points.device)
    return (d + dup.to(d.dtype) * 1e6).topk(k, dim=-1, largest=False).indices


def edge_features(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x: B x C x N, idx: B x N x k -> B x 2C x N x k of [x_i, x_j - x_i]."""
    B, C, N = x.shape
    k = idx.shape[-1]
    flat = idx.reshape(B, 1, N * k).expand(-1, C, -1)
    neigh = x.gather(2, flat).reshape(B, C, N, k)
    center = x.unsqueeze(-1).expand(-1, -1, -1, k)
    return torch.cat([center, neigh - center], dim=1)


class EdgeConv(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(2 * cin, cout, 1)

    def forward(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv(edge_features(x, idx))).max(dim=-1).values


def _mlp(widths: list[int], per_point: bool = True) -> nn.Sequential:
    """Layers of ``widths`` with ReLU between them: 1x1 convolutions over the points (``per_point``), or
    linear layers on a global feature."""
    layer = (lambda cin, cout: nn.Conv1d(cin, cout, 1)) if per_point else nn.Linear
    layers: list[nn.Module] = []
    for cin, cout in itertools.pairwise(widths[:-1]):
        layers += [layer(cin, cout), nn.ReLU(inplace=True)]
    layers.append(layer(widths[-2], widths[-1]))
    return nn.Sequential(*layers)


class PoseNet(nn.Module):
    def __init__(self, cfg: PoseNetConfig):
        super().__init__()
        if cfg.rotation not in ("anchors", "regression"):
            raise ValueError(f"PoseNetConfig.rotation must be 'anchors' or 'regression', got {cfg.rotation!r}")
        if cfg.crop_size % 8:
            raise ValueError(f"PoseNetConfig.crop_size={cfg.crop_size} must be divisible by 8")
        self.cfg = cfg
        self.n_rot = 1 if cfg.rotation == "regression" else cfg.n_anchors
        anchors = rotation_anchors(cfg.n_anchors) if cfg.rotation == "anchors" else torch.tensor([[1.0, 0, 0, 0]])
        self.register_buffer("anchors", anchors)

        self.color = PSPNet(cfg.color)
        e1, e2, e3 = cfg.edge
        c1, c2 = cfg.color_fuse
        self.edge1 = EdgeConv(3, e1)
        self.edge2 = EdgeConv(e1, e2)
        self.edge3 = EdgeConv(e2, e3)
        self.col1 = nn.Conv1d(cfg.color.out_channels, c1, 1)
        self.col2 = nn.Conv1d(c1, c2, 1)
        point_ch, fused_ch = e2 + c1, e3 + c2
        t1, t2 = cfg.trunk
        # ReLU before the average pool, as DenseFusion does.
        self.t_trunk = nn.Sequential(_mlp([fused_ch, t1, t2]), nn.ReLU(inplace=True))
        self.r_trunk = None if cfg.shared_global else nn.Sequential(_mlp([fused_ch, t1, t2]), nn.ReLU(inplace=True))
        # The average-pooled global feature differs by <1% between instances at initialisation,
        # and the sigma head then learns one anchor ranking for every instance (measured on the
        # overfit test: 1.3-3x in 1000 steps). BatchNorm over the batch makes the differences
        # visible (10-40x in 200 steps). In eval mode it uses running statistics, so inference
        # stays independent of the batch; training needs batches of 2 or more.
        self.r_norm = nn.BatchNorm1d(t2)
        h1, h2, h3 = cfg.head
        n = cfg.n_objects
        self.t_head = _mlp([point_ch + t2, h1, h2, h3, 3 * n])
        self.q_head = _mlp([t2, h1, h2, h3, self.n_rot * 4 * n], per_point=False)
        self.s_head = _mlp([t2, h1, h2, h3, self.n_rot * n], per_point=False)

    def forward(self, rgb: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor):
        B, N, _ = points.shape
        if rgb.shape[0] != B or choose.shape != (B, N) or obj_idx.shape != (B,):
            raise ValueError(
                f"PoseNet.forward: rgb {tuple(rgb.shape)}, points {tuple(points.shape)}, choose "
                f"{tuple(choose.shape)} and obj_idx {tuple(obj_idx.shape)} disagree on B={B}, N={N}"
            )
        # a data-dependent check would break a compiled graph (the pipeline builds obj_idx from known classes)
        if not torch.compiler.is_compiling() and (int(obj_idx.min()) < 0 or int(obj_idx.max()) >= self.cfg.n_objects):
            raise ValueError(f"PoseNet.forward: obj_idx {obj_idx.tolist()} outside 0..{self.cfg.n_objects - 1}")
        feat = self.color(rgb)  # B x C x S x S
        C = feat.shape[1]
        col = feat.flatten(2).gather(2, choose[:, None, :].expand(-1, C, -1))  # B x C x N

        # voting needs directions only, so centring (and scaling) the cloud loses nothing
        xyz = (points - points.mean(dim=1, keepdim=True)) * self.cfg.geometry_scale
        idx = knn(xyz, self.cfg.k)
        g1 = self.edge1(xyz.transpose(1, 2), idx)
        geo64 = self.edge2(g1, idx)
        col64 = F.relu(self.col1(col))
        point_feat = torch.cat([geo64, col64], 1)
        geo128 = self.edge3(geo64, idx)
        col128 = F.relu(self.col2(col64))
        fused = torch.cat([geo128, col128], 1)

        t_global = self.t_trunk(fused).mean(-1)  # B x 1024
        r_global = t_global if self.r_trunk is None else self.r_trunk(fused).mean(-1)
        r_global = self.r_norm(r_global)

        n = self.cfg.n_objects
        rows = torch.arange(B, device=points.device)
        vec = self.t_head(torch.cat([point_feat, t_global[..., None].expand(-1, -1, N)], 1))  # B x 3n x N
        vec = vec.reshape(B, n, 3, N)[rows, obj_idx].transpose(1, 2)
        directions = F.normalize(vec, dim=-1)

        A = self.n_rot
        raw = self.q_head(r_global).reshape(B, n, A, 4)[rows, obj_idx]
        dq = F.normalize(raw + raw.new_tensor([1.0, 0.0, 0.0, 0.0]), dim=-1)  # starts near the identity
        quats = quaternion_multiply(dq, self.anchors.to(dq.dtype).expand(B, A, 4))
        logits = self.s_head(r_global).reshape(B, n, A)[rows, obj_idx]
        return PoseOutput(quats, torch.sigmoid(logits), logits, directions)

    @torch.no_grad()
    def predict(self, rgb, points, choose, obj_idx) -> Prediction:
        """Eval-mode forward; the rotation of the anchor with the lowest sigma."""
        was_training = self.training
        self.eval()
        try:
            out = self(rgb, points, choose, obj_idx)
        finally:
            self.train(was_training)
        out = PoseOutput(*(x.float() for x in out))  # under autocast: the rotations are built in float32
        best = out.sigma.argmin(dim=1)
        q = out.quats[torch.arange(len(best), device=best.device), best]
        return Prediction(quaternion_to_matrix(q), best, out.sigma, out.directions, out.quats)


def build_pose_net(config: str | PoseNetConfig = "paper", n_objects: int = 1, n_anchors: int = 60, **overrides):
    """The pose network of ``config`` ("paper" or "lite", or a PoseNetConfig) for ``n_objects`` classes."""
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"build_pose_net: config {config!r} is not one of {sorted(CONFIGS)}")
        config = CONFIGS[config]
    if n_anchors not in (12, 24, 60):
        raise ValueError(f"build_pose_net: n_anchors must be 12, 24 or 60, got {n_anchors}")
    if n_objects < 1:
        raise ValueError(f"build_pose_net: n_objects must be >= 1, got {n_objects}")
    return PoseNet(replace(config, n_objects=n_objects, n_anchors=n_anchors, **overrides))
