"""model/inference/tracker.py: a track follows its object on new depth, is lost when the object is not there,
and keeps one of the symmetric equivalents."""

import itertools

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.inference.nearest import NearestGrid
from model.inference.refine import model_normals
from model.inference.symmetry import canonical, nearest_equivalent
from model.inference.tracker import TrackConfig, grid_pad, grown, track_step

K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
H, W = 240, 320
HALF = np.array([0.04, 0.025, 0.015])  # an 8 x 5 x 3 cm box


def _surface(n, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3)) * HALF
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.where(rng.random(n) < 0.5, -1, 1) * HALF[face]
    return p


MODEL = _surface(1000, 0)  # TrackConfig.model_points
NORMALS = model_normals(torch.tensor(MODEL)).numpy()
DIAMETER = float(2 * np.linalg.norm(HALF))


def _depth(R, t, noise=0.0, seed=1, floor=0.7):
    """The box at (R, t) in front of a floor at ``floor`` m: each pixel's ray cast onto the box exactly."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    o = -R.T @ t  # the camera centre in the box frame
    d = rays @ R  # the rays in the box frame (R^T r for each)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-HALF - o) / d, (HALF - o) / d
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    depth = np.where((near <= far) & (near > 0), near, floor)  # the ray parameter is the depth, as z = 1
    depth = depth + np.random.default_rng(seed).normal(0, noise, depth.shape)
    return depth.astype(np.float32)


_GRIDS: dict[float, NearestGrid] = {}


def _step(depth, R, t, cfg=None):
    """One track_step as the pipeline runs it: with the model's nearest-point grid (test_nearest.py)."""
    cfg = cfg or TrackConfig()
    pad = grid_pad(cfg)
    if pad not in _GRIDS:
        _GRIDS[pad] = NearestGrid(MODEL, pad)
    grid = _GRIDS[pad]
    (r,) = track_step(depth, K, [MODEL], [NORMALS], [(R, t)], cfg, grids=[grid])
    return r


def _angle(Ra, Rb):
    return np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude())


R_TRUE = Rotation.from_euler("xyz", [25, -35, 40], degrees=True).as_matrix()
T_TRUE = np.array([0.02, -0.01, 0.5])


def test_a_track_follows_its_object_from_a_nearby_pose():
    depth = _depth(R_TRUE, T_TRUE)
    R0 = Rotation.from_euler("xyz", [3, -2, 2], degrees=True).as_matrix() @ R_TRUE
    r = _step(depth, R0, T_TRUE + np.array([0.006, -0.004, 0.005]))  # 9 mm and 4 degrees off: held
    assert r.lost is None, r
    for _ in range(6):  # and settled within a few frames
        r = _step(depth, r.R_m2c, r.t_m2c)
    assert np.linalg.norm(r.t_m2c - T_TRUE) < 0.0015 and _angle(r.R_m2c, R_TRUE) < 1.0
    assert r.points >= 200 and r.residual < 0.001 and r.inlier_fraction > 0.9 and r.free_space < 0.05


def test_a_track_is_lost_when_its_object_is_gone_or_the_pose_is_far_off():
    gone = _step(_depth(R_TRUE, T_TRUE + np.array([0.3, 0, 0])), R_TRUE, T_TRUE)  # it moved out of its region
    assert gone.lost is not None and "depth points" in gone.lost
    off = _step(_depth(R_TRUE, T_TRUE), R_TRUE, T_TRUE + np.array([0.0, 0.0, -0.08]))  # 8 cm in front of it
    assert off.lost is not None


def test_a_static_object_under_fresh_noise_keeps_a_steady_pose():
    R, t = R_TRUE, T_TRUE
    poses = []
    for k in range(30):
        r = _step(_depth(R_TRUE, T_TRUE, noise=0.001, seed=k), R, t)
        assert r.lost is None, (k, r.lost)
        R, t = r.R_m2c, r.t_m2c
        poses.append((R, t))
    jitter_mm = [1000 * np.linalg.norm(b[1] - a[1]) for a, b in itertools.pairwise(poses)]
    jitter_deg = [_angle(a[0], b[0]) for a, b in itertools.pairwise(poses)]
    assert np.median(jitter_mm) <= 1.0 and np.median(jitter_deg) <= 0.5, (np.median(jitter_mm), np.median(jitter_deg))
    assert np.linalg.norm(t - T_TRUE) < 0.003  # no drift either


def test_a_box_sliding_along_its_long_side_is_followed_where_a_wide_band_lets_it_slip():
    """1.5 mm a frame along the box's long side, 2 mm of noise, a floor 3 cm behind: the ICP band of 5 mm
    follows; point-to-plane on the whole 2 cm region (floor included) slips by centimetres."""
    from dataclasses import replace

    R = Rotation.from_euler("xyz", [35, 25, 30], degrees=True).as_matrix()
    t0 = np.array([0.0, 0.0, 0.6])

    def follow(cfg):
        Rk, tk = R, t0
        for k in range(1, 31):
            t = t0 + k * 0.0015 * R[:, 0]
            r = _step(_depth(R, t, noise=0.002, seed=k, floor=0.63), Rk, tk, cfg)
            assert r.lost is None, (k, r.lost)
            Rk, tk = r.R_m2c, r.t_m2c
        return 1000 * np.linalg.norm(tk - t), _angle(Rk, R)

    err_mm, err_deg = follow(TrackConfig())
    assert err_mm < 1.5 and err_deg < 1.0, (err_mm, err_deg)
    wide = replace(TrackConfig(), icp_gate=0.02)
    assert follow(replace(wide, normal_gate_deg=0.0))[0] > 10.0
    assert follow(wide)[0] < 6.0  # the normals' gate keeps most of the floor's pairs out even then


def _on_floor(R, t, noise, seed):
    """The box at (R, t) lying on a floor (the plane of its -z face), each pixel's ray cast exactly."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    o, d = -R.T @ t, rays @ R  # the camera centre and the rays in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-HALF - o) / d, (HALF - o) / d
        near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
        floor = (-HALF[2] - o[2]) / d[..., 2]
    depth = np.where((near <= far) & (near > 0), near, np.where(floor > 0, floor, 0.0))
    return (depth + np.random.default_rng(seed).normal(0, noise, depth.shape)).astype(np.float32)


def test_a_block_on_the_floor_stays_put_where_the_floor_at_its_foot_would_pull_it():
    """A still box lying on a floor, 1.5 mm of fresh noise a frame, 90 frames, four views: the floor at the
    box's foot lies within the ICP band of its sides' lowest points; paired with them it pulls the box along
    the floor a little every frame (TrackConfig.normal_gate_deg 0). With the pairs gated by the depth's normals
    (the default) the box stays within 2 mm."""
    from dataclasses import replace

    def drift(cfg, R, t):
        Rk, tk = R, t
        for k in range(90):
            r = _step(_on_floor(R, t, 0.0015, k), Rk, tk, cfg)
            assert r.lost is None, (k, r.lost)
            Rk, tk = r.R_m2c, r.t_m2c
        return 1000 * np.linalg.norm(tk - t)

    gated, ungated = [], []
    for tilt, yaw in itertools.product((40, 55), (10, 35)):
        R = Rotation.from_euler("xz", [180 - tilt, yaw], degrees=True).as_matrix()  # looking down at it
        t = np.array([0.0, 0.0, 0.55])
        gated.append(drift(TrackConfig(), R, t))
        ungated.append(drift(replace(TrackConfig(), normal_gate_deg=0.0), R, t))
    assert max(gated) < 2.0, gated
    assert np.mean(ungated) > 2 * np.mean(gated) and min(ungated) > 2.0, (ungated, gated)


def test_the_turns_hold_steadies_a_still_pose_and_a_turning_object_is_still_followed():
    """TrackConfig.hold_turn: against the turn held like the translation (hold), less rotation jitter under 2 mm
    of noise; a box turning 1 degree a frame (30 deg/s at 30 Hz) with no common motion to predict it: followed
    within 2 degrees on every frame."""
    from dataclasses import replace

    def jitter(cfg):
        R, t, turns = R_TRUE, T_TRUE, []
        for k in range(40):
            r = _step(_depth(R_TRUE, T_TRUE, noise=0.002, seed=100 + k), R, t, cfg)
            turns.append(_angle(R, r.R_m2c))
            R, t = r.R_m2c, r.t_m2c
        return float(np.median(turns[1:]))

    cfg = TrackConfig()
    assert cfg.hold_turn > cfg.hold
    steadier, as_translation = jitter(cfg), jitter(replace(cfg, hold_turn=cfg.hold))
    assert steadier < 0.85 * as_translation, (steadier, as_translation)
    Rk, tk = R_TRUE, T_TRUE
    for k in range(1, 31):
        R = Rotation.from_euler("y", k, degrees=True).as_matrix() @ R_TRUE
        r = _step(_depth(R, T_TRUE, noise=0.001, seed=k), Rk, tk)
        assert r.lost is None, (k, r.lost)
        Rk, tk = r.R_m2c, r.t_m2c
        assert _angle(Rk, R) < 2.0, (k, _angle(Rk, R))


HALF_TURN_X = np.diag([1.0, -1.0, -1.0, 1.0]).reshape(-1)
QUARTER_Y = np.array([0, 0, 1, 0, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 0, 1.0])


@pytest.mark.parametrize(
    "discrete, axis",
    [
        ((HALF_TURN_X,), None),  # a box's half turn
        (
            (
                QUARTER_Y,
                np.diag([-1.0, 1.0, -1.0, 1.0]).reshape(-1),
                np.array([0, 0, -1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0, 1.0]),
            ),
            None,
        ),  # a lego brick's quarter turns
        ((), np.array([0.0, 0.0, 1.0])),  # a continuous axis alone
        ((HALF_TURN_X,), np.array([0.0, 0.0, 1.0])),  # a cylinder: the axis and the flip
    ],
    ids=["half turn", "quarter turns", "continuous axis", "axis and flip"],
)
def test_the_symmetric_equivalent_nearest_the_last_pose_is_kept(discrete, axis):
    rng = np.random.default_rng(7)
    for _ in range(20):
        prev = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        small = Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix()
        # the new estimate is the previous pose moved a little, then turned by a symmetry of the object
        S = np.asarray(discrete[rng.integers(len(discrete))]).reshape(4, 4)[:3, :3] if discrete else np.eye(3)
        turn = Rotation.from_rotvec(rng.uniform(-np.pi, np.pi) * axis).as_matrix() if axis is not None else np.eye(3)
        new = small @ prev @ S @ turn
        got = nearest_equivalent(new, prev, discrete, axis)
        assert _angle(got, prev) < _angle(small @ prev, prev) + 1e-6  # no flip: at most the small motion
        # and still a pose of the same object: an equivalent of the estimate
        if axis is None:
            assert min(_angle(got, new @ np.asarray(D).reshape(4, 4)[:3, :3]) for D in [np.eye(4), *discrete]) < 1e-6
        else:
            assert (
                min(
                    abs(1 - (got @ axis) @ (new @ np.asarray(D).reshape(4, 4)[:3, :3] @ axis))
                    for D in [np.eye(4), *discrete]
                )
                < 1e-9
            )
        # a new track's canonical choice does not depend on which equivalent the detection returned
        np.testing.assert_allclose(canonical(new, discrete, axis), canonical(small @ prev, discrete, axis), atol=1e-6)


def test_without_symmetries_the_pose_is_its_own_equivalent():
    R = Rotation.from_euler("xyz", [10, 100, -40], degrees=True).as_matrix()
    np.testing.assert_allclose(nearest_equivalent(R, np.eye(3)), R)
    np.testing.assert_allclose(canonical(R), R)


def test_the_common_motion_predicts_a_camera_moving_over_still_objects_and_ignores_one_track():
    from model.inference.tracker import CommonMotion

    rng = np.random.default_rng(3)
    poses = [(Rotation.random(random_state=i).as_matrix(), np.array([0.1 * i - 0.2, 0.05 * i, 0.6])) for i in range(5)]
    models = [_surface(200, i) for i in range(5)]
    M = Rotation.from_euler("xyz", [0.2, 0.6, 0.1], degrees=True).as_matrix()  # the camera's motion per frame
    m_t = np.array([0.0015, -0.001, 0.0005])
    cm = CommonMotion()
    for _ in range(8):
        after = [(M @ R, M @ t + m_t) for R, t in poses]
        noisy = [
            (Rotation.from_rotvec(rng.normal(0, 0.004, 3)).as_matrix() @ R, t + rng.normal(0, 3e-4, 3))
            for R, t in after
        ]
        noisy[2] = poses[2]  # one track did not move (a block that slid back along its side): outvoted
        cm.update(poses, noisy, models)
        poses = after
    R_pred, t_pred = cm.predict(*poses[0])
    R_true, t_true = M @ poses[0][0], M @ poses[0][1] + m_t
    assert np.linalg.norm(t_pred - t_true) < 1e-3 and _angle(R_pred, R_true) < 0.25
    assert np.linalg.norm(t_pred - poses[0][1]) > 1.5e-3  # it does predict a motion
    cm.update(poses[:2], poses[:2], models[:2])  # fewer than min_tracks: no prediction
    assert np.array_equal(cm.predict(*poses[0])[0], poses[0][0])


@pytest.mark.parametrize("shape, r", [((200, 220), 7), ((37, 300), 10), ((5, 4), 3), ((64, 64), 0)])
def test_a_silhouette_grows_as_max_pooling_grows_it(shape, r):
    x = (np.random.default_rng(r).random(shape) > 0.98).astype(np.int32)
    x[0, -1] = 1  # a corner: the window runs off the image
    pool = torch.nn.functional.max_pool2d
    want = pool(torch.tensor(x, dtype=torch.float32)[None, None], 2 * r + 1, stride=1, padding=r)[0, 0] > 0
    assert np.array_equal(grown(x, r), want.numpy())


@pytest.mark.parametrize("mode", ["plane", "point"])
def test_the_trackers_icp_steps_as_the_detections_icp(mode):
    """tracker.icp (numpy, float64) and refine.icp (torch, the detection's refinement) are one method: from
    the same start on the same points they reach the same pose."""
    from model.inference import refine, tracker

    depth = _depth(R_TRUE, T_TRUE, noise=0.001)
    R0 = Rotation.from_euler("xyz", [3, -2, 2], degrees=True).as_matrix() @ R_TRUE
    t0 = T_TRUE + np.array([0.006, -0.004, 0.005])
    ((obs, _, _),) = tracker.region_points(depth, K, MODEL[None], R0[None], t0[None], TrackConfig(), np.array([0.004]))
    pts, valid = obs[None], np.ones((1, len(obs)), dtype=bool)
    nrm = NORMALS[None] if mode == "plane" else None
    R_np, t_np = tracker.icp(pts, valid, MODEL[None], R0[None], t0[None], 5, 0.01, nrm, 10.0)
    T = lambda x: torch.tensor(x)  # noqa: E731
    R_t, t_t = refine.icp(
        T(pts), T(valid), T(MODEL[None]), T(R0[None]), T(t0[None]), 5, 0.01, None if nrm is None else T(nrm), 10.0
    )
    assert _angle(R_np[0], R_t[0].numpy()) < 1e-4 and np.linalg.norm(t_np[0] - t_t[0].numpy()) < 1e-7
    assert _angle(R_np[0], R0) > 1.0  # and it moved


def test_the_depth_normals_are_the_surfaces_and_none_at_a_depth_edge():
    """tracker.depth_normals on a tilted plane: its normal (towards the camera), within 0.5 degrees without
    noise and well inside the 30-degree gate at 1 mm of noise; none (NaN) next to a depth step, where a
    neighbour has no reading, and at the crop's edge."""
    from model.inference.tracker import _back_project, depth_normals

    n_true = np.array([0.0, -np.sin(0.5), -np.cos(0.5)])  # a table seen from above, tilted by 0.5 rad
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    plane = -0.6 / (rays @ n_true)  # the plane n . p = 0.6, 0.6-0.8 m away
    flat = (v > 5) & (v < 95) & (u > 5) & (u < 195) & ~((np.abs(v - 50) <= 2) & (np.abs(u - 50) <= 2))
    for noise, limit in ((0.0, 0.5), (0.001, 15.0)):
        depth = plane + np.random.default_rng(0).normal(0, noise, plane.shape)
        depth[100:, 200:] -= 0.05  # a box's top: a step
        depth[50, 50] = 0.0  # a hole
        depth = depth.astype(np.float32)
        vv, uu = np.nonzero(depth > 0)
        n = np.full((H, W, 3), np.nan)
        n[vv, uu] = depth_normals(depth, vv, uu, 0, 0, K, 2, _back_project(depth, vv, uu, 0, 0, K))
        angle = np.degrees(np.arccos(np.clip(n[flat] @ n_true, -1, 1)))
        assert np.isfinite(angle).all() and np.median(angle) < limit, (noise, np.median(angle))
        edge = ((np.abs(v - 100) <= 1) & (u > 205)) | ((np.abs(u - 200) <= 1) & (v > 105))
        assert np.isnan(n[edge]).all()
        assert np.isnan(n[(v == 50) & (np.abs(u - 50) == 2)]).all()  # the hole is their neighbour
        assert np.isnan(n[(u < 2) | (v >= H - 2)]).all()  # off the crop


def test_the_log_map_is_scipys_at_every_angle():
    """tracker._rotvec (the ICP's motion prior, the common motion's smoothing) against scipy's Rotation: random
    angles, angles down to 1e-12 rad, and up to a half turn, where it hands over to scipy."""
    from model.inference.tracker import _rotvec

    rng = np.random.default_rng(5)
    axes = rng.normal(size=(3000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [rng.uniform(0, np.pi, 1000), 10 ** rng.uniform(-12, -2, 1000), np.pi - 10 ** rng.uniform(-9, -0.5, 1000)]
    )
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    w = _rotvec(R)
    assert np.abs(Rotation.from_rotvec(w).as_matrix() - R).max() < 1e-12
    assert np.abs(np.linalg.norm(w, axis=1) - angles).max() < 1e-12
    assert np.array_equal(_rotvec(np.eye(3)[None]), np.zeros((1, 3)))
