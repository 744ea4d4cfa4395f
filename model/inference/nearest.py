"""Nearest model point by lookup: a grid over each object's model frame that lists, per cell, the model
points nearest its centre, so that finding an observed point's nearest model point costs a few distances
instead of one to every model point.

Tracking asks for the nearest model point of every observed point eight times a frame (the region's gate,
five ICP steps, the checks). Against 1000 model points, every distance measured was about half of a
tracked frame's time on a CPU. Here a point is moved into the model frame (a rigid motion keeps
distances), its cell is looked up, and only the ``k`` candidates stored there are measured.

Exactness: a cell's candidates are the ``k`` model points nearest its centre. A point anywhere in the cell
has its true nearest among them unless the ``k``-th candidate is farther than the first by more than the
cell's diagonal; with 2 mm cells and k = 8 on 1000 model points of the demo objects, 99.98-100% of points
within 4 mm of the surface get the exact nearest, and the rest one less than 0.4 mm farther
(test/test_nearest.py). A point outside the grid (more than ``pad`` from the model's box, so farther than
``pad`` from any model point) gets distance ``inf``: every caller gates or clamps distances below ``pad``.

numpy, float64, like the tracker that uses it (tracker.py says why). Built once per object (scipy's k-d
tree on the cell centres: 0.2-0.7 s for a 10-14 cm object on the project's CPU machine; ~6 MB at most for
the demo objects). No rclpy.
"""

from __future__ import annotations

import numpy as np

CELL_M = 0.002
CANDIDATES = 8


class NearestGrid:
    """One object's lookup grid: ``model`` (M x 3 [m], model frame), cells of ``cell``
    m over its box grown by ``pad`` m, ``k`` candidate model points per cell."""

    def __init__(self, model, pad: float, cell: float = CELL_M, k: int = CANDIDATES):
        from scipy.spatial import cKDTree

        pts = np.asarray(model, dtype=np.float64)
        k = min(int(k), len(pts))
        self.cell, self.pad, self.k = float(cell), float(pad), k
        lo = pts.min(0) - pad
        dims = np.ceil((pts.max(0) + pad - lo) / cell).astype(np.int64)
        ijk = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
        _, cand = cKDTree(pts).query(lo + (ijk + 0.5) * cell, k)
        self.lo, self.dims, self.model = lo, dims, pts
        self.candidates = cand.reshape(len(ijk), k).astype(np.int16 if len(pts) < 2**15 else np.int32)


class GridBatch:
    """The grids of a frame's tracks, queried together (tracks may share an object)."""

    def __init__(self, grids: list[NearestGrid]):
        self.grids = grids
        M = len(grids[0].model)  # the same M for every object
        # each model coordinate in one flat array, and where each track's model starts in it: reads by
        # flat index are several times faster than numpy's fancy indexing over two axes
        # (float32: a distance of a few mm within a 0.1 m model frame keeps ~1e-8 m)
        self.xyz = [np.ascontiguousarray(c, dtype=np.float32) for c in np.concatenate([g.model for g in grids]).T]
        self.offset = (np.arange(len(grids)) * M)[:, None, None]
        self.lo = np.stack([g.lo for g in grids])[:, None]  # n x 1 x 3
        self.dims = np.stack([g.dims for g in grids])[:, None]  # n x 1 x 3
        self.udims = self.dims.astype(np.uint64)  # the same, to compare with a cell index's bits
        self.cell = grids[0].cell
        self.k = min(g.k for g in grids)

    def query(self, points: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest model point of each of ``points`` (n x N x 3, camera frame) to track i's model posed at
        (R n x 3 x 3, t n x 3): (distance n x N [m], index n x N into the model points); ``inf`` and 0 for
        a point outside its grid."""
        p = (points - t[:, None]) @ R  # model frame: R^T (p - t), row vectors
        ijk = np.floor((p - self.lo) / self.cell).astype(np.int64)
        dims = self.dims
        u, ud = ijk.view(np.uint64), self.udims  # as unsigned, a negative index is beyond every dimension
        inside = (u[..., 0] < ud[..., 0]) & (u[..., 1] < ud[..., 1]) & (u[..., 2] < ud[..., 2])
        ijk = np.minimum(np.maximum(ijk, 0), dims - 1)
        flat = (ijk[..., 0] * dims[..., 1] + ijk[..., 1]) * dims[..., 2] + ijk[..., 2]
        cand = np.stack([np.take(g.candidates, f, axis=0) for g, f in zip(self.grids, flat, strict=True)])
        cand = cand[..., : self.k]  # n x N x k
        at = cand + self.offset
        q = p.astype(np.float32)
        d2 = sum((q[..., i, None] - c[at]) ** 2 for i, c in enumerate(self.xyz))
        j = d2.argmin(-1)[..., None]
        d = np.sqrt(np.take_along_axis(d2, j, -1)[..., 0], dtype=np.float64)
        idx = np.take_along_axis(cand, j, -1)[..., 0].astype(np.int64)
        return np.where(inside, d, np.inf), np.where(inside, idx, 0)
