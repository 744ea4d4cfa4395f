"""Nearest model point by lookup: a grid over each object's model frame that lists, per cell, the model
points nearest its centre, so that finding an observed point's nearest model point costs a few distances
instead of one to every model point.

Tracking asks for the nearest model point of every observed point eight times a frame (the region's gate,
five ICP steps, the checks). Against 1000 model points by ``torch.cdist`` that was about half of a tracked
frame's time on a CPU. Here a point is moved into the model frame (a rigid motion keeps distances), its
cell is looked up, and only the ``k`` candidates stored there are measured.

Exactness: a cell's candidates are the ``k`` model points nearest its centre. A point anywhere in the cell
has its true nearest among them unless the ``k``-th candidate is farther than the first by more than the
cell's diagonal; with 2 mm cells and k = 8 on 1000 model points of the demo objects, 99.98-100% of points
within 4 mm of the surface get the exact nearest, and the rest one less than 0.4 mm farther
(test/test_nearest.py). A point outside the grid (more than ``pad`` from the model's box, so farther than
``pad`` from any model point) gets distance ``inf``: every caller gates or clamps distances below ``pad``.

Built once per object (scipy's k-d tree on the cell centres: 0.2-0.7 s for a 10-14 cm object on the
project's CPU machine; ~6 MB at most for the demo objects). No rclpy.
"""

from __future__ import annotations

import math

import numpy as np
import torch

CELL_M = 0.002
CANDIDATES = 8


class NearestGrid:
    """One object's lookup grid: ``model`` (M x 3 [m], model frame), cells of ``cell`` m over its box grown
    by ``pad`` m, ``k`` candidate model points per cell."""

    def __init__(self, model: torch.Tensor, pad: float, cell: float = CELL_M, k: int = CANDIDATES):
        from scipy.spatial import cKDTree

        pts = model.detach().double().cpu().numpy()
        k = min(int(k), len(pts))
        self.cell, self.pad, self.k = float(cell), float(pad), k
        lo = pts.min(0) - pad
        dims = np.ceil((pts.max(0) + pad - lo) / cell).astype(np.int64)
        ijk = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
        _, cand = cKDTree(pts).query(lo + (ijk + 0.5) * cell, k)
        cand = cand.reshape(len(ijk), k)
        self.lo = torch.tensor(lo, dtype=model.dtype, device=model.device)
        self.dims = torch.tensor(dims, device=model.device)
        self.candidates = torch.from_numpy(cand.astype(np.int16 if len(pts) < 2**15 else np.int32)).to(model.device)
        self.model = model


class GridBatch:
    """The grids of a frame's tracks, queried together (tracks may share an object)."""

    def __init__(self, grids: list[NearestGrid]):
        self.grids = grids
        self.models = torch.stack([g.model for g in grids])  # n x M x 3 (the same M for every object)
        self.lo = torch.stack([g.lo for g in grids])  # n x 3
        self.dims = torch.stack([g.dims for g in grids])  # n x 3
        self.cell = grids[0].cell
        self.k = min(g.k for g in grids)

    def query(self, points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest model point of each of ``points`` (n x N x 3, camera frame) to track i's model posed at
        (R n x 3 x 3, t n x 3): (distance n x N [m], index n x N into the model points); ``inf`` and 0 for
        a point outside its grid."""
        p = (points - t[:, None]) @ R  # model frame: R^T (p - t), row vectors
        ijk = torch.floor((p - self.lo[:, None]) / self.cell).long()
        dims = self.dims[:, None]
        inside = ((ijk >= 0) & (ijk < dims)).all(-1)
        ijk = torch.minimum(ijk.clamp(min=0), dims - 1)
        flat = (ijk[..., 0] * dims[..., 1] + ijk[..., 1]) * dims[..., 2] + ijk[..., 2]
        cand = torch.stack([g.candidates[f, : self.k] for g, f in zip(self.grids, flat, strict=True)]).long()
        n, N = cand.shape[:2]
        m = self.models.gather(1, cand.reshape(n, N * self.k, 1).expand(-1, -1, 3)).reshape(n, N, self.k, 3)
        d, j = (p[:, :, None] - m).norm(dim=-1).min(-1)
        idx = cand.gather(-1, j[..., None])[..., 0]
        return torch.where(inside, d, torch.full_like(d, math.inf)), torch.where(inside, idx, torch.zeros_like(idx))
