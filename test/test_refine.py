"""Depth-based verification of the top-k anchors and ICP (model/inference/refine.py)."""

import math

import pytest
import torch
from synthetic_pose import asymmetric_model, random_rotations

from model import geodesic_angle, matrix_to_quaternion, quaternion_to_matrix
from model.inference.refine import RefineConfig, icp, kabsch, verify_and_refine


def _axis_angle(axis, deg):
    a = torch.tensor(axis, dtype=torch.float32)
    a = a / a.norm()
    h = math.radians(deg) / 2
    return quaternion_to_matrix(torch.cat([torch.tensor([math.cos(h)]), a * math.sin(h)]))


def _observed(model, R, t, n=256, seed=0):
    """The camera-facing half of the posed model, subsampled (a partial view, as a depth camera sees it)."""
    cam = model @ R.T + t
    front = cam[cam[:, 2] < t[2]]
    g = torch.Generator().manual_seed(seed)
    return front[torch.randint(0, len(front), (n,), generator=g)] + 0.0005 * torch.randn(n, 3, generator=g)


def test_kabsch_recovers_a_rigid_motion_and_ignores_zero_weights():
    src = torch.randn(1, 50, 3, generator=torch.Generator().manual_seed(1))
    R = random_rotations(1, seed=3)
    t = torch.tensor([[0.1, -0.2, 0.7]])
    dst = src @ R.transpose(1, 2) + t[:, None]
    dst[0, :5] += 1.0  # outliers, weighted out
    w = torch.ones(1, 50)
    w[0, :5] = 0
    R2, t2 = kabsch(src, dst, w)
    torch.testing.assert_close(R2, R, atol=1e-5, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-5, rtol=0)
    assert torch.linalg.det(R2).item() == pytest.approx(1.0, abs=1e-5)  # a rotation, never a reflection


def test_icp_converges_from_a_small_error_on_a_partial_view():
    model = asymmetric_model(400, seed=1)
    R = random_rotations(1, seed=7)[0]
    t = torch.tensor([0.02, -0.01, 0.6])
    obs = _observed(model, R, t)[None]
    R0 = (_axis_angle([1, 2, 0.5], 12) @ R)[None]
    t0 = (t + torch.tensor([0.006, -0.004, 0.005]))[None]
    R1, t1 = icp(obs, torch.ones(1, 256, dtype=torch.bool), model[None], R0, t0, iters=20, trunc=0.03)
    assert math.degrees(geodesic_angle(R0, R[None]).item()) > 11
    assert math.degrees(geodesic_angle(R1, R[None]).item()) < 2.0
    assert (t1[0] - t).norm().item() < 0.002


def test_verification_finds_the_right_anchor_that_sigma_ranked_low():
    model = asymmetric_model(400, seed=2)
    R = random_rotations(2, seed=11)
    t = torch.tensor([[0.0, 0.0, 0.6], [0.05, 0.02, 0.7]])
    obs = torch.stack([_observed(model, R[i], t[i], seed=i) for i in range(2)])
    A = 8
    # anchors: the truth perturbed by 10 degrees at index 5, far-off rotations elsewhere
    quats = torch.stack(
        [
            matrix_to_quaternion(torch.stack([_axis_angle([1, 0, 0], 60 + 30 * a) @ R[i] for a in range(A)]))
            for i in range(2)
        ]
    )
    quats[:, 5] = matrix_to_quaternion(torch.stack([_axis_angle([0, 1, 1], 10) @ R[i] for i in range(2)]))
    sigma = torch.arange(A, dtype=torch.float32).expand(2, A).clone()  # the network ranks anchor 5 sixth
    valid = torch.ones(2, 256, dtype=torch.bool)
    mdl = model.expand(2, -1, -1)
    R1, _, a1, _ = verify_and_refine(obs, valid, quats, sigma, t, mdl, RefineConfig(top_k=1, icp_iters=5))
    Rk, tk, ak, res = verify_and_refine(obs, valid, quats, sigma, t, mdl, RefineConfig(top_k=8, icp_iters=5))
    assert a1.tolist() == [0, 0] and ak.tolist() == [5, 5]
    assert (geodesic_angle(R1, R) > math.radians(30)).all()  # the lowest sigma alone: far off
    assert (geodesic_angle(Rk, R) < math.radians(2)).all()  # verified and refined: right
    assert ((tk - t).norm(dim=-1) < 0.003).all() and (res < 0.002).all()


def test_a_prior_pose_competes_with_the_anchors_and_wins_only_where_it_fits_better():
    model = asymmetric_model(400, seed=2)
    R = random_rotations(3, seed=12)
    t = torch.tensor([[0.0, 0.0, 0.6], [0.05, 0.02, 0.7], [-0.04, 0.01, 0.65]])
    obs = torch.stack([_observed(model, R[i], t[i], seed=i) for i in range(3)])
    A = 4
    wrong = torch.stack([torch.stack([_axis_angle([1, 0, 0], 60 + 40 * a) @ R[i] for a in range(A)]) for i in range(3)])
    quats = matrix_to_quaternion(wrong)
    quats[1, 2] = matrix_to_quaternion(_axis_angle([0, 1, 1], 8) @ R[1])  # instance 1: one anchor is right
    sigma = torch.arange(A, dtype=torch.float32).expand(3, A).clone()
    valid = torch.ones(3, 256, dtype=torch.bool)
    mdl = model.expand(3, -1, -1)
    cfg = RefineConfig(top_k=A, icp_iters=5)
    # the priors: near the truth for instance 0, 90 degrees off for instance 1, none for instance 2
    R_p = torch.stack([_axis_angle([0, 0, 1], 4) @ R[0], _axis_angle([0, 0, 1], 90) @ R[1], R[2]])
    has = torch.tensor([True, True, False])
    info = {}
    Rk, _, _, _ = verify_and_refine(obs, valid, quats, sigma, t, mdl, cfg, prior=(R_p, t, has), info=info)
    R0, _, _, _ = verify_and_refine(obs, valid, quats, sigma, t, mdl, cfg)
    assert info["from_prior"].tolist() == [True, False, False]
    assert geodesic_angle(Rk[0], R[0]) < math.radians(2)  # the prior won, refined
    assert geodesic_angle(R0[0], R[0]) > math.radians(30)  # every anchor alone is wrong
    assert geodesic_angle(Rk[1], R[1]) < math.radians(2)  # the right anchor beat the wrong prior
    assert torch.equal(Rk[2], R0[2])  # no prior: as without


def test_twin_turns_recover_a_pose_that_every_anchor_had_turned_the_wrong_way():
    """Every anchor holds the object turned 135 degrees about one of its principal axes (a handle on the wrong
    side, a bunny facing backwards): ICP from them stalls; the twins of the kept pose include the way back."""
    model = asymmetric_model(400, seed=2)
    x = model - model.mean(0)
    axes = torch.linalg.eigh(x.T @ x)[1]
    R = random_rotations(2, seed=5)
    t = torch.tensor([[0.0, 0.0, 0.6], [0.03, -0.02, 0.65]])
    obs = torch.stack([_observed(model, R[i], t[i], seed=i) for i in range(2)])
    c = model.mean(0)
    quats, t0 = [], []
    for i, j in ((0, 0), (1, 2)):  # instance i: turned about principal axis j, about the model's centroid
        P = _axis_angle(axes[:, j].tolist(), 135)
        Rw = R[i] @ P
        quats.append(matrix_to_quaternion(Rw)[None].expand(4, 4))
        t0.append(R[i] @ c + t[i] - Rw @ c)  # the same centroid: the voted centre is right
    quats, t0 = torch.stack(quats), torch.stack(t0)
    args = (obs, torch.ones(2, 256, dtype=torch.bool), quats, torch.rand(2, 4), t0, model.expand(2, -1, -1))
    info0, info8 = {}, {}
    R0, _, _, res0 = verify_and_refine(*args, RefineConfig(top_k=4, icp_iters=5, polish_iters=5), info=info0)
    R8, t8, _, res8 = verify_and_refine(
        *args, RefineConfig(top_k=4, icp_iters=5, polish_iters=5, twin_steps=8), info=info8
    )
    assert info0["from_twin"].tolist() == [False, False] and info8["from_twin"].tolist() == [True, True]
    assert (geodesic_angle(R0, R) > math.radians(30)).all()  # ICP alone stays on the wrong side
    assert (geodesic_angle(R8, R) < math.radians(2)).all() and ((t8 - t).norm(dim=-1) < 0.003).all()
    assert (res8 < res0).all()
    # pruned: of the 21 twins only the 2 that fit best unrefined get ICP; the way back is one of them
    R2, _, _, _ = verify_and_refine(
        *args, RefineConfig(top_k=4, icp_iters=5, polish_iters=5, twin_steps=8, twin_keep=2)
    )
    assert (geodesic_angle(R2, R) < math.radians(2)).all()


def test_the_pipeline_needs_model_points_for_refinement():
    from model import build_pose_net
    from model.inference.config import PipelineConfig
    from model.inference.pipeline import PosePipeline

    net = build_pose_net("lite", n_objects=1)
    with pytest.raises(ValueError, match="need the objects' model points"):
        PosePipeline(None, net, [5], PipelineConfig(verify_top_k=10))
    with pytest.raises(ValueError, match="1 objects"):
        PosePipeline(None, net, [5], PipelineConfig(), model_points=[torch.zeros(10, 3)] * 2)
    PosePipeline(None, net, [5], PipelineConfig(verify_top_k=10, icp_iters=5), model_points=[torch.zeros(10, 3)])


def test_many_instances_are_refined_in_chunks_with_the_same_result():
    from model.inference import refine

    model = asymmetric_model(200, seed=4)
    B = 5
    R = random_rotations(B, seed=5)
    t = torch.tensor([0.0, 0.0, 0.6]).expand(B, 3).clone()
    obs = torch.stack([_observed(model, R[i], t[i], n=64, seed=i) for i in range(B)])
    q = matrix_to_quaternion(R)[:, None].expand(B, 4, 4).clone()
    sigma = torch.rand(B, 4, generator=torch.Generator().manual_seed(0))
    args = (obs, torch.ones(B, 64, dtype=torch.bool), q, sigma, t, model.expand(B, -1, -1))
    info_w, info_c = {}, {}
    whole = verify_and_refine(
        *args, RefineConfig(top_k=4, icp_iters=2, twin_steps=2), info=info_w
    )  # + 3 half-turn twins
    old = refine._MAX_HYPOTHESES
    refine._MAX_HYPOTHESES = 8  # 2 instances x 4 hypotheses per call
    try:
        chunked = verify_and_refine(*args, RefineConfig(top_k=4, icp_iters=2, twin_steps=2), info=info_c)
    finally:
        refine._MAX_HYPOTHESES = old
    for a, b in zip(whole, chunked, strict=True):
        torch.testing.assert_close(a, b)
    assert info_c["from_twin"].shape == (B,) and info_c["from_twin"].tolist() == info_w["from_twin"].tolist()


def test_the_depth_gate_drops_a_mask_bleeding_onto_the_background():
    import numpy as np

    from model import build_pose_net
    from model.inference.config import PipelineConfig
    from model.inference.crops import depth_gate
    from model.inference.pipeline import PosePipeline

    cube = torch.tensor([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
    pipe = PosePipeline(
        None, build_pose_net("lite", n_objects=1), [5], PipelineConfig(depth_gate=0.5), model_points=[cube]
    )
    assert pipe.diameters[0] == pytest.approx(0.1 * math.sqrt(3))
    depth = np.zeros((20, 20), np.float32)
    depth[:, :12] = 0.60  # the object: most of the mask, so the median is its depth
    depth[:, 12:] = 0.95  # the table behind it, 35 cm away
    depth[0, 0] = 0.0  # a hole
    mask = np.ones((20, 20), bool)  # the predicted mask covers both
    d = pipe.diameters[0]
    kept = depth_gate(mask, depth, d, 0.5, 30)
    assert kept[:, :12].sum() == 239 and not kept[:, 12:].any()
    assert depth_gate(mask, depth, d, 0.0, 30) is mask  # off
    assert depth_gate(mask, depth, d, 0.5, 500) is mask  # too little would be left: keep the mask as it is


def test_the_size_gate_skips_a_region_wider_than_the_object_and_says_so():
    """A 10 cm cube at 0.6 m: its own 100 px mask passes; a floor patch named as the cube, 1.2 m wide at
    1.2 m, is skipped with the reason; the whole frame's pipeline reports it among the skipped."""
    import numpy as np

    from model import build_pose_net
    from model.inference.config import PipelineConfig
    from model.inference.crops import size_gate
    from model.inference.pipeline import PosePipeline
    from model.inference.segnet import Instance

    cube = torch.tensor([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
    pipe = PosePipeline(
        None, build_pose_net("lite", n_objects=1), [5], PipelineConfig(size_gate=1.5), model_points=[cube]
    )
    K = np.array([[500.0, 0, 200], [0, 500.0, 150], [0, 0, 1]])
    depth = np.full((300, 400), 1.2, np.float32)
    depth[100:200, 150:250] = 0.6  # the cube: 100 px = 12 cm at 0.6 m
    cube_mask = np.zeros_like(depth, bool)
    cube_mask[100:200, 150:250] = True
    size_gate(cube_mask, depth, K, pipe.diameters[0], 1.5, 30)  # passes
    floor = np.zeros_like(depth, bool)
    floor[250:, :] = True  # 400 px at 1.2 m = 0.96 m across
    with pytest.raises(ValueError, match=r"region spans \d+ mm, more than size_gate 1.5"):
        size_gate(floor, depth, K, pipe.diameters[0], 1.5, 30)
    rgb = np.zeros((300, 400, 3), np.uint8)
    _, skipped = pipe.estimate(rgb, depth, K, [Instance(1, floor, (0, 250, 400, 300), 0.9, int(floor.sum()))])
    assert len(skipped) == 1 and "size_gate" in skipped[0].reason
    size_gate(floor, depth, K, pipe.diameters[0], 0.0, 30)  # off
    pipe.cfg = PipelineConfig(size_gate=0.0)
    _, skipped = pipe.estimate(rgb, depth, K, [Instance(1, floor, (0, 250, 400, 300), 0.9, int(floor.sum()))])
    assert not any("size_gate" in s.reason for s in skipped)


def _plate_with_stalk():
    """A 4 cm square plate (z = 0) with a 3 cm stalk along +z: turned over, the stalk points the other way,
    and the plate alone cannot tell the two apart."""
    g = torch.linspace(-0.02, 0.02, 9)
    plate = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    plate = torch.cat([plate, torch.zeros(len(plate), 1)], 1)
    stalk = torch.stack([torch.zeros(15), torch.zeros(15), torch.linspace(0.002, 0.03, 15)], 1)
    return torch.cat([plate, stalk])


def _plate_scene():
    """Camera at the origin looking along +z; the plate faces it at 0.5 m with the stalk pointing away (hidden
    behind it); the table at 0.8 m. Returns model, depth, K, observed points, the true and the flipped pose."""
    model = _plate_with_stalk()
    K = torch.tensor([[500.0, 0, 50], [0, 500.0, 50], [0, 0, 1]])
    depth = torch.full((100, 100), 0.8)
    depth[30:71, 30:71] = 0.5  # the plate: +-2 cm at 0.5 m = +-20 px
    t = torch.tensor([0.0, 0.0, 0.5])
    R_true = torch.eye(3)
    R_flip = _axis_angle([1, 0, 0], 180)  # the plate onto itself, the stalk towards the camera
    obs = model[:81] + t  # the camera sees the plate only
    return model, depth, K, obs, R_true, R_flip, t


def test_free_space_tells_a_hidden_part_from_one_the_camera_would_see():
    from model.inference.refine import free_space_violation

    model, depth, K, _, R_true, R_flip, t = _plate_scene()
    posed = torch.stack([model @ R_true.T + t, model @ R_flip.T + t])
    v = free_space_violation(posed, depth, K, tol=0.01, margin_px=4)
    assert v[0].item() == 0.0  # the stalk is behind the plate: occluded, costs nothing
    # flipped, the stalk's points more than 1 cm in front of the plate (z < 0.49 m) are where the camera saw it
    n_front = int((posed[1, 81:, 2] < 0.49).sum())
    assert n_front >= 10
    assert v[1].item() == pytest.approx(n_front / len(model))


def test_free_space_reads_the_nearest_depth_near_a_rim_and_holes_as_unknown():
    from model.inference.refine import free_space_violation, nearest_depth

    depth = torch.full((20, 30), 0.8)
    depth[:, :10] = 0.5
    depth[15, 25] = 0.0  # a hole
    near = nearest_depth(depth, 2)
    assert near[5, 11].item() == 0.5 and near[5, 12].item() == pytest.approx(0.8)  # the rim reaches 2 px out
    assert near[15, 23].item() == 0.0 and near[15, 22].item() == pytest.approx(0.8)  # a hole: unknown, 2 px out
    assert torch.equal(nearest_depth(depth, 0), depth)
    K = torch.tensor([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    # a point at 0.6 m over pixel (11, 5): the table (0.8) is behind it, but the object's rim is 2 px away
    p = torch.tensor([[[11 * 0.6 / 100, 5 * 0.6 / 100, 0.6]]])
    assert free_space_violation(p, depth, K, tol=0.01, margin_px=0).item() == 1.0
    assert free_space_violation(p, depth, K, tol=0.01, margin_px=2).item() == 0.0
    # the crop the test filters gives what a full-image filter gives
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(3, 50, 3, generator=g) * torch.tensor([0.2, 0.15, 0.5]) + torch.tensor([0.0, 0.0, 0.4])
    near = nearest_depth(depth, 3)
    u, v = (100 * pts[..., 0] / pts[..., 2]).round(), (100 * pts[..., 1] / pts[..., 2]).round()
    d = near[v.long().clamp(0, 19), u.long().clamp(0, 29)]
    full = (u <= 29) & (v <= 19) & (d > 0) & (pts[..., 2] < d - 0.01)
    assert 0 < full.float().mean() < 1
    torch.testing.assert_close(free_space_violation(pts, depth, K, tol=0.01, margin_px=3), full.float().mean(-1))


def test_verification_with_free_space_rejects_the_pose_that_invents_a_visible_part():
    model, depth, K, obs, R_true, R_flip, t = _plate_scene()
    quats = matrix_to_quaternion(torch.stack([R_flip, R_true]))[None]  # B=1, A=2
    sigma = torch.tensor([[0.1, 0.2]])  # the flipped pose ranks first
    args = (obs[None], torch.ones(1, 81, dtype=torch.bool), quats, sigma, t[None], model[None])
    _, _, anchor, res = verify_and_refine(*args, RefineConfig(top_k=2, icp_iters=0, trunc=0.02))
    assert anchor.item() == 0 and res.item() < 1e-6  # both fit the plate perfectly: the depth fit cannot choose
    _, _, anchor, res = verify_and_refine(
        *args, RefineConfig(top_k=2, icp_iters=0, trunc=0.02, free_space_weight=1.0), depth=depth, K=K
    )
    assert anchor.item() == 1 and res.item() < 1e-6
    with pytest.raises(ValueError, match="depth image and K"):
        verify_and_refine(*args, RefineConfig(top_k=2, icp_iters=0, free_space_weight=1.0))


def test_the_support_term_rejects_the_pose_through_the_table_for_an_instance_standing_on_it():
    from model.inference.refine import below_support

    model, _, _, obs, R_true, R_flip, t = _plate_scene()
    # the plate lies on a table 5 mm behind it: the stalk must point towards the camera (hidden from the depth in
    # this test: the observed points are the plate's, which both poses fit alike)
    table = (torch.tensor([0.0, 0.0, -1.0]), torch.tensor(0.505))  # n . x + offset > 0 on the camera's side
    posed = torch.stack([model @ R_true.T + t, model @ R_flip.T + t])
    below = below_support(posed, table, tol=0.01)
    n_under = int((posed[0, :, 2] > 0.515).sum())
    assert n_under >= 5 and below[0].item() == pytest.approx(n_under / len(model)) and below[1].item() == 0.0
    quats = matrix_to_quaternion(torch.stack([R_true, R_flip]))[None]
    sigma = torch.tensor([[0.1, 0.2]])  # the pose through the table ranks first
    args = (obs[None], torch.ones(1, 81, dtype=torch.bool), quats, sigma, t[None], model[None])
    cfg = RefineConfig(top_k=2, icp_iters=0, trunc=0.02, support_weight=1.0)
    assert verify_and_refine(*args, RefineConfig(top_k=2, icp_iters=0, trunc=0.02))[2].item() == 0  # depth: a tie
    assert verify_and_refine(*args, cfg, support=table)[2].item() == 1
    assert verify_and_refine(*args, cfg)[2].item() == 0  # no plane found: no term
    # a plane 5 cm in front of the plate: the instance's own points lie under it, so it does not stand on it
    # (an object beside a raised plane, or seen past its edge): no term
    assert verify_and_refine(*args, cfg, support=(table[0], torch.tensor(0.45)))[2].item() == 0


def test_the_verification_stage_finds_the_table_in_the_frame_and_keeps_the_pose_above_it():
    """verify() with the pipeline's settings: the support plane comes from the frame's depth (the table around
    the plate), and support_weight decides between the two poses the plate's points cannot."""
    from dataclasses import replace

    import numpy as np

    from model.inference.config import PipelineConfig
    from model.inference.posenet import Prediction
    from model.inference.refine import verify

    model, _, K, obs, R_true, R_flip, t = _plate_scene()
    depth = np.full((100, 100), 0.505, np.float32)  # the plate lies on a table 5 mm behind it
    depth[30:71, 30:71] = 0.5
    quats = matrix_to_quaternion(torch.stack([R_true, R_flip]))[None]  # anchor 0 puts the stalk through the table
    pred = Prediction(R_true[None], torch.tensor([0]), torch.tensor([[0.1, 0.2]]), torch.zeros(1, 81, 3), quats)
    cfg = PipelineConfig(verify_top_k=2, icp_iters=0, polish_iters=0, twin_steps=0, free_space_weight=0.0)
    args = (obs[None], pred, t[None], torch.tensor([False]), model[None], None, None, None, depth, K.numpy())
    assert verify(*args, replace(cfg, support_weight=0.0)).anchor.item() == 0
    kept = verify(*args, replace(cfg, support_weight=1.0))
    assert kept.anchor.item() == 1 and geodesic_angle(kept.R, R_flip[None]).item() < 1e-3


def test_polish_refines_the_kept_pose_and_reports_its_residual():
    model = asymmetric_model(400, seed=1)
    R = random_rotations(1, seed=7)[0]
    t = torch.tensor([0.02, -0.01, 0.6])
    obs = _observed(model, R, t)[None]
    q0 = matrix_to_quaternion(_axis_angle([1, 2, 0.5], 10) @ R)[None, None]  # one anchor, 10 degrees off
    args = (obs, torch.ones(1, 256, dtype=torch.bool), q0, torch.zeros(1, 1), t[None], model[None])
    R0, _, _, res0 = verify_and_refine(*args, RefineConfig(top_k=1, icp_iters=0, trunc=0.03))
    R1, t1, _, res1 = verify_and_refine(*args, RefineConfig(top_k=1, icp_iters=0, trunc=0.03, polish_iters=20))
    assert math.degrees(geodesic_angle(R0, R[None]).item()) > 9
    assert math.degrees(geodesic_angle(R1, R[None]).item()) < 2.0 and (t1[0] - t).norm().item() < 0.002
    assert res1.item() < 0.5 * res0.item()


def test_free_space_on_the_whole_frame_equals_the_boxes_and_survives_nan_poses():
    from model.inference.refine import free_space_violation

    model, depth, K, _, R_true, R_flip, t = _plate_scene()
    posed = torch.stack([model @ R_true.T + t, model @ R_flip.T + t, model @ R_flip.T + t + 0.03])
    boxes = torch.stack([free_space_violation(p, depth, K, 0.01, margin_px=4, box=True) for p in posed])
    whole = free_space_violation(posed, depth, K, 0.01, margin_px=4, box=False)  # what a GPU runs
    assert boxes[0] == 0 and boxes[1] > 0
    torch.testing.assert_close(boxes, whole)
    posed[0, :5] = float("nan")
    for box in (True, False):
        assert torch.isfinite(free_space_violation(posed, depth, K, 0.01, margin_px=4, box=box)).all()


def _ellipsoid(n, seed, axes=(0.05, 0.03, 0.02)):
    """n points on an ellipsoid's surface and their unit normals (model frame) [m]."""
    g = torch.Generator().manual_seed(seed)
    u = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    a = torch.tensor(axes)
    return u * a, torch.nn.functional.normalize(u / a, dim=-1)


def test_model_normals_are_the_surface_normals_up_to_sign():
    from model.inference.refine import model_normals

    pts, true = _ellipsoid(1000, seed=0)
    n = model_normals(pts)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(1000))
    assert (n * true).sum(-1).abs().median() > 0.99
    g = torch.linspace(-0.02, 0.02, 10)
    plane = torch.cat([torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2), torch.zeros(100, 1)], 1)
    assert (model_normals(plane)[:, 2].abs() > 0.999).all()
    big, big_true = _ellipsoid(5000, seed=1)  # more points than one distance block
    assert (model_normals(big) * big_true).sum(-1).abs().median() > 0.99
    for m in (0, 1, 2):  # no plane to find: still unit vectors, no error
        torch.testing.assert_close(model_normals(torch.rand(m, 3)).norm(dim=-1), torch.ones(m))


def test_surface_fit_measures_the_distance_to_the_surface_not_to_the_sparse_points():
    from model.inference.refine import fit_residual, model_normals, point_spacing, surface_fit

    g = torch.linspace(-0.05, 0.05, 11)  # a 10 cm plate sampled every 1 cm
    plate = torch.cat([torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2), torch.zeros(121, 1)], 1)
    torch.testing.assert_close(point_spacing(plate), torch.tensor(0.01))
    nrm = model_normals(plate)
    fine = torch.linspace(-0.045, 0.045, 31)  # observed on the plate between the model points
    obs = torch.cat([torch.stack(torch.meshgrid(fine, fine, indexing="ij"), -1).reshape(-1, 2), torch.zeros(961, 1)], 1)
    ok = torch.ones(961, dtype=torch.bool)
    sp = point_spacing(plate)
    assert fit_residual(obs, ok, plate, 0.02) > 0.003  # the point distance: held up by the spacing
    assert surface_fit(obs, ok, plate, nrm, 0.02, sp) < 1e-6  # on the surface
    above = obs + torch.tensor([0.0, 0.0, 0.004])
    torch.testing.assert_close(surface_fit(above, ok, plate, nrm, 0.02, sp), torch.tensor(0.004))
    beside = torch.tensor([[0.05 + 0.03, 0.0, 0.0]])  # 3 cm past the edge, in the plate's plane
    torch.testing.assert_close(surface_fit(beside, ok[:1], plate, nrm, 0.05, sp), torch.tensor(0.02))
    assert surface_fit(beside, ok[:1], plate, nrm, 0.015, sp) == 0.015  # truncated


def test_point_to_plane_icp_is_not_held_at_the_model_points_spacing():
    """The observed surface is sampled elsewhere than the model's few points: point-to-point pairs each observed
    point with a model point up to half a spacing away and stalls there; point-to-plane slides onto the surface."""
    from model.inference.refine import model_normals

    dense, _ = _ellipsoid(4000, seed=1)
    model = dense[:300]  # sparse: ~5 mm between points
    normals = model_normals(dense)[:300]
    R = random_rotations(1, seed=5)[0]
    t = torch.tensor([0.01, 0.02, 0.5])
    obs = _observed(dense[300:], R, t, seed=2)[None]
    valid = torch.ones(1, 256, dtype=torch.bool)
    R0 = (_axis_angle([0.3, 1, 0.2], 8) @ R)[None]
    t0 = (t + torch.tensor([0.004, -0.003, 0.004]))[None]
    err = {}
    for mode, nrm in (("point", None), ("plane", normals[None])):
        R1, t1 = icp(obs, valid, model[None], R0, t0, iters=15, trunc=0.02, normals=nrm)
        err[mode] = (math.degrees(geodesic_angle(R1, R[None]).item()), (t1[0] - t).norm().item())
    assert err["plane"][0] < 1.0 and err["plane"][1] < 0.001
    assert err["plane"][0] < 0.5 * err["point"][0]


def test_point_to_plane_icp_keeps_a_pose_it_cannot_improve_and_stays_finite_on_a_symmetric_object():
    from model.inference.refine import model_normals

    R = random_rotations(2, seed=9)
    t = torch.tensor([[0.0, 0.0, 0.6], [0.02, 0.0, 0.7]])
    # a cylinder: the turn about its axis is constrained by no pair (the damping keeps it finite)
    th = torch.linspace(0, 2 * math.pi, 400)
    z = torch.linspace(-0.04, 0.04, 400)[torch.randperm(400, generator=torch.Generator().manual_seed(0))]
    cyl = torch.stack([0.03 * th.cos(), 0.03 * th.sin(), z], 1)
    nrm = model_normals(cyl)
    obs = torch.stack([_observed(cyl, R[i], t[i], seed=i) for i in range(2)])
    valid = torch.ones(2, 256, dtype=torch.bool)
    valid[1] = False  # no observed point: the pose stays as it is
    R1, t1 = icp(
        obs, valid, cyl[None].expand(2, -1, -1), R, t + 0.003, iters=10, trunc=0.02, normals=nrm[None].expand(2, -1, -1)
    )
    assert torch.isfinite(R1).all() and torch.isfinite(t1).all()
    torch.testing.assert_close(R1 @ R1.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5, rtol=0)
    # on the true surface: the refined model, seen in the true model frame, lies on the 3 cm cylinder (the turn
    # about the axis and the slide along it are free, so this is the test, not a point-to-point distance)
    back = (cyl @ R1[0].T + t1[0] - t[0]) @ R[0]
    assert (back[:, :2].norm(dim=1) - 0.03).abs().mean() < 0.0005
    assert (R1[0][:, 2] @ R[0][:, 2]).abs() > math.cos(math.radians(1.0))  # the axis is found
    torch.testing.assert_close(t1[1], t[1] + 0.003)
    torch.testing.assert_close(R1[1], R[1])


def test_the_pipeline_rejects_an_unknown_icp_mode():
    from model import build_pose_net
    from model.inference.config import PipelineConfig
    from model.inference.pipeline import PosePipeline

    net = build_pose_net("lite", n_objects=1)
    with pytest.raises(ValueError, match="icp_mode must be one of plane, point, got 'planar'"):
        PosePipeline(None, net, [5], PipelineConfig(icp_mode="planar"), model_points=[torch.zeros(10, 3)])
    for bad in ({"twin_steps": -1}, {"twin_keep": -2}):
        with pytest.raises(ValueError, match="twin_steps and twin_keep must be >= 0"):
            PosePipeline(None, net, [5], PipelineConfig(**bad), model_points=[torch.zeros(10, 3)])


def test_the_window_read_at_the_points_is_nearest_depth_exactly():
    """free_space_violation reads nearest_depth at the points when that is cheaper than filtering the box: the
    same values, holes and the image's border included."""
    from model.inference.refine import _window_min_at, nearest_depth

    g = torch.Generator().manual_seed(0)
    depth = torch.rand(60, 80, generator=g) + 0.5
    depth[torch.rand(60, 80, generator=g) < 0.05] = 0.0  # holes
    u = torch.cat([torch.randint(0, 80, (500,), generator=g), torch.tensor([0, 79, 0, 79])])
    v = torch.cat([torch.randint(0, 60, (500,), generator=g), torch.tensor([0, 0, 59, 59])])  # the corners
    for r in (1, 2, 3):
        assert torch.equal(_window_min_at(depth, u, v, r), nearest_depth(depth, r)[v, u])
