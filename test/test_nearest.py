"""model/inference/nearest.py: the grid lookup finds the same nearest model point as measuring every distance,
in the model's own frame and for posed models, and tracking with it follows as tracking without it."""

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from test_tracker import MODEL, R_TRUE, T_TRUE, K, _depth

from model.inference.nearest import GridBatch, NearestGrid
from model.inference.refine import model_normals
from model.inference.tracker import TrackConfig, grid_pad, track_step

PAD = grid_pad(TrackConfig())


def _sphere(n, radius, seed):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


def _near_surface(model, n, spread, seed):
    rng = np.random.default_rng(seed)
    return model[rng.integers(0, len(model), n)] + rng.normal(0, spread, (n, 3))


def _exact(points, model):
    return cKDTree(model).query(points)


def test_the_grid_finds_the_exact_nearest_model_point_for_points_near_the_surface():
    grid = NearestGrid(MODEL, PAD)
    q = _near_surface(MODEL, 20000, 0.004, 1)
    d, j = GridBatch([grid]).query(q[None], np.eye(3)[None], np.zeros((1, 3)))
    d_true, _ = _exact(q, MODEL)
    np.testing.assert_allclose(d[0], np.linalg.norm(q - MODEL[j[0]], axis=-1), atol=1e-6)  # index and distance agree
    exact = np.abs(d[0] - d_true) < 1e-6
    assert exact.mean() >= 0.995, exact.mean()
    assert float((d[0] - d_true).max()) < 0.001  # and a miss is a near neighbour, not a far one


def test_a_point_beyond_the_pad_is_outside_and_farther_than_every_gate():
    grid = NearestGrid(MODEL, PAD)
    far = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, -0.2], [0.0, 0.0, 0.0]])  # two outside, the box centre inside
    d, j = GridBatch([grid]).query(far[None], np.eye(3)[None], np.zeros((1, 3)))
    assert np.isinf(d[0, :2]).all() and int(j[0, 0]) == 0
    assert np.isfinite(d[0, 2]) and abs(float(d[0, 2]) - float(_exact(far[2:], MODEL)[0][0])) < 1e-6


def test_a_batch_of_posed_objects_matches_every_distance_measured():
    sphere = _sphere(1000, 0.035, 2)
    grids = [NearestGrid(MODEL, PAD), NearestGrid(sphere, PAD)]
    models = [MODEL, sphere, MODEL]  # two tracks of one object share its grid
    R = Rotation.from_euler("xyz", [[20, -30, 50], [0, 90, 10], [-60, 5, 170]], degrees=True).as_matrix()
    t = np.array([[0.02, -0.01, 0.5], [-0.1, 0.05, 0.7], [0.1, 0.1, 0.6]])
    posed = [m @ R[i].T + t[i] for i, m in enumerate(models)]
    q = np.stack([_near_surface(p, 3000, 0.003, 3 + i) for i, p in enumerate(posed)])
    d, j = GridBatch([grids[0], grids[1], grids[0]]).query(q, R, t)
    for i, p in enumerate(posed):
        d_true, _ = _exact(q[i], p)
        # the candidates' distances in float32: they agree to ~1 um
        assert (np.abs(d[i] - d_true) < 5e-6).mean() >= 0.995, i
        np.testing.assert_allclose(d[i], np.linalg.norm(q[i] - p[j[i]], axis=-1), atol=5e-6)


def test_tracking_with_the_grid_follows_like_tracking_without_it():
    depth = _depth(R_TRUE, T_TRUE, noise=0.001)
    R0 = Rotation.from_euler("xyz", [3, -2, 2], degrees=True).as_matrix() @ R_TRUE
    t0 = T_TRUE + np.array([0.006, -0.004, 0.005])
    normals = model_normals(torch.tensor(MODEL)).numpy()
    (a,) = track_step(depth, K, [MODEL], [normals], [(R0, t0)])
    (b,) = track_step(depth, K, [MODEL], [normals], [(R0, t0)], grids=[NearestGrid(MODEL, PAD)])
    assert a.lost is None and b.lost is None
    assert np.linalg.norm(a.t_m2c - b.t_m2c) < 1e-4
    assert np.degrees(Rotation.from_matrix(a.R_m2c.T @ b.R_m2c).magnitude()) < 0.05
    assert a.points == b.points and abs(a.residual - b.residual) < 1e-5
    assert abs(a.inlier_fraction - b.inlier_fraction) < 0.01
