"""Losses: L_R's minimum, symmetric ShapeMatch, L_reg, gradients, and a tiny overfit run."""

import math

import pytest
import torch
from synthetic_pose import rotation_error_deg, samples

from model import build_pose_net, matrix_to_quaternion, quaternion_multiply, quaternion_to_matrix, rotation_anchors
from model.offline.losses import (
    LossWeights,
    anchor_regulariser,
    pose_loss,
    ranking_loss,
    rotation_loss,
    shape_match,
    translation_loss,
)
from voting_cuda import ransac_vote


def rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("d", [0.02, 0.1, 0.37, 0.8])
def test_rotation_loss_is_minimal_at_sigma_equal_d(d):
    sigma = torch.linspace(0.005, 0.995, 9901)
    logits = torch.logit(sigma)
    values = torch.stack([rotation_loss(torch.tensor([[d]]), lg.reshape(1, 1)) for lg in logits])
    assert sigma[values.argmin()].item() == pytest.approx(d, abs=2e-4)
    # and it is ln(sigma) + d / sigma
    s500 = sigma[500].item()
    assert values[500].item() == pytest.approx(math.log(s500) + d / s500, rel=1e-5)


def square_ring(M=64, radius=0.05):
    """Points with 4-fold symmetry about z (a square ring), and a 4-fold symmetry transform."""
    k = torch.arange(M, dtype=torch.float32)
    side = (k % (M // 4)) / (M // 4) * 2 - 1
    quarter = (k // (M // 4)).long()
    pts = torch.stack([torch.ones(M), side, torch.zeros(M)], 1) * radius
    return torch.stack([rot_z(math.pi / 2 * int(q)) @ p for q, p in zip(quarter, pts, strict=True)])


def test_symmetric_shape_match_is_invariant_under_the_symmetry():
    pts = square_ring()[None]
    R_gt = quaternion_to_matrix(torch.nn.functional.normalize(torch.tensor([[0.8, 0.1, -0.3, 0.2]]), dim=-1))
    q_pred = torch.nn.functional.normalize(torch.tensor([[[0.7, 0.2, -0.2, 0.4]]]), dim=-1)
    sym, asym = torch.tensor([True]), torch.tensor([False])
    base = shape_match(q_pred, R_gt, pts, sym)
    for k in (1, 2, 3):
        R_sym = R_gt @ rot_z(math.pi / 2 * k)  # the same object pose, another symmetric equivalent
        torch.testing.assert_close(shape_match(q_pred, R_sym, pts, sym), base, atol=1e-6, rtol=0)
        assert not torch.allclose(shape_match(q_pred, R_sym, pts, asym), shape_match(q_pred, R_gt, pts, asym))
    # a prediction equal to a symmetric equivalent has zero symmetric loss, not zero asymmetric loss
    q_equiv = matrix_to_quaternion(R_gt @ rot_z(math.pi / 2))[None]
    assert shape_match(q_equiv, R_gt, pts, sym).item() < 1e-4  # float32 cdist rounding
    assert shape_match(q_equiv, R_gt, pts, asym).item() > 0.03


def test_shape_match_asymmetric_by_hand():
    pts = torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]])
    q = matrix_to_quaternion(rot_z(math.pi))[None, None]
    # 180 deg about z moves each point by 2 x 0.1 m
    assert shape_match(q, torch.eye(3)[None], pts, torch.tensor([False])).item() == pytest.approx(0.2, abs=1e-6)


def test_regulariser_zero_inside_own_cells_positive_outside():
    anchors = rotation_anchors(60)
    small = quaternion_multiply(
        torch.nn.functional.normalize(torch.tensor([1.0, 0.05, -0.03, 0.02]), dim=0).expand(60, 4), anchors
    )[None]
    assert anchor_regulariser(small, anchors).item() == 0.0
    # double cover: -q is the same rotation and must not be penalised
    flipped = small.clone()
    flipped[0, ::2] *= -1
    assert anchor_regulariser(flipped, anchors).item() == 0.0
    # prediction 7 sitting on anchor 0's rotation is outside its own cell
    stray = small.clone()
    stray[0, 7] = anchors[0]
    val = anchor_regulariser(stray, anchors).item()
    expected = (1.0 - (anchors[0] @ anchors[7]).abs().item()) / 60
    assert val == pytest.approx(expected, rel=1e-5) and val > 0


def test_translation_loss_zero_for_true_vectors():
    pts = torch.randn(2, 50, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.6])
    t = torch.tensor([[0.0, 0.0, 0.6], [0.01, 0.0, 0.62]])
    exact = torch.nn.functional.normalize(t[:, None] - pts, dim=-1)
    assert translation_loss(exact, pts, t).item() == 0.0
    assert translation_loss(-exact, pts, t).item() > 1.0


def test_ranking_loss_prefers_lowest_sigma_on_lowest_error():
    d = torch.tensor([[0.40, 0.03, 0.55, 0.30]])
    right = torch.logit(torch.tensor([[0.5, 0.05, 0.6, 0.4]]))  # anchor 1 most certain, as it should be
    wrong = torch.logit(torch.tensor([[0.05, 0.5, 0.6, 0.4]]))  # anchor 0 most certain
    assert ranking_loss(d, right).item() < ranking_loss(d, wrong).item()
    logits = wrong.clone().requires_grad_()
    ranking_loss(d, logits).backward()
    assert logits.grad[0, 0] < 0 < logits.grad[0, 1]  # a descent step raises sigma_0 and lowers sigma_1


def test_total_weights_and_ablation_switches():
    net = build_pose_net("lite", n_objects=1)
    s = samples(2, net.cfg.n_points, net.cfg.crop_size)
    out = net(s["rgb"], s["points"], s["choose"], s["obj_idx"])
    gt = (s["R_gt"], s["t_gt"], s["points"], s["model_points"], s["diameters"], torch.zeros(2, dtype=torch.bool))
    L = pose_loss(out, net.anchors, *gt)
    torch.testing.assert_close(L.total, L.rotation + 2 * L.regulariser + 5 * L.translation)
    no_reg = pose_loss(out, net.anchors, *gt, weights=LossWeights(regulariser=0.0))
    assert no_reg.regulariser.item() == 0.0
    torch.testing.assert_close(no_reg.total, L.rotation + 5 * L.translation)
    assert L.ranking.item() == 0.0
    ranked = pose_loss(out, net.anchors, *gt, weights=LossWeights(ranking=0.5))
    assert ranked.ranking.item() > 0.0
    torch.testing.assert_close(ranked.total, L.total + 0.5 * ranked.ranking)
    reg_net = build_pose_net("lite", n_objects=1, rotation="regression")
    rout = reg_net(s["rgb"], s["points"], s["choose"], s["obj_idx"])
    R = pose_loss(rout, reg_net.anchors, *gt, regression=True)
    assert R.shape_match.shape == (2, 1)
    torch.testing.assert_close(R.total, R.shape_match.mean() + 5 * R.translation)


def test_gradients_reach_every_head():
    net = build_pose_net("lite", n_objects=2)
    s = samples(3, net.cfg.n_points, net.cfg.crop_size, n_objects=2)
    out = net(s["rgb"], s["points"], s["choose"], s["obj_idx"])
    L = pose_loss(
        out,
        net.anchors,
        s["R_gt"],
        s["t_gt"],
        s["points"],
        s["model_points"],
        s["diameters"],
        torch.tensor([False, True, False]),
    )
    L.total.backward()
    for name in (
        "color",
        "edge1",
        "edge2",
        "edge3",
        "col1",
        "col2",
        "t_trunk",
        "r_trunk",
        "r_norm",
        "t_head",
        "q_head",
        "s_head",
    ):
        grads = [p.grad for p in getattr(net, name).parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), name
        assert sum(g.abs().sum() for g in grads) > 0, f"no gradient reaches {name}"


@pytest.mark.slow
def test_tiny_overfit_lite():
    """4 samples, 200 Adam steps of the lite config: rotation and translation errors fall >= 5x."""
    torch.manual_seed(0)
    net = build_pose_net("lite", n_objects=1)
    s = samples(4, net.cfg.n_points, net.cfg.crop_size, seed=0)
    sym = torch.zeros(4, dtype=torch.bool)

    def errors():
        p = net.predict(s["rgb"], s["points"], s["choose"], s["obj_idx"])
        vote = ransac_vote(s["points"], p.directions, generator=torch.Generator().manual_seed(0))
        return rotation_error_deg(p.R, s["R_gt"]).mean().item(), (vote.center - s["t_gt"]).norm(dim=-1).mean().item()

    rot0, trans0 = errors()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(200):
        out = net(s["rgb"], s["points"], s["choose"], s["obj_idx"])
        loss = pose_loss(out, net.anchors, s["R_gt"], s["t_gt"], s["points"], s["model_points"], s["diameters"], sym)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    rot1, trans1 = errors()
    assert rot1 * 5 <= rot0, f"rotation error {rot0:.1f} -> {rot1:.1f} deg"
    assert trans1 * 5 <= trans0, f"translation error {trans0 * 1000:.1f} -> {trans1 * 1000:.1f} mm"
    assert rot1 < 25.0 and trans1 < 0.01
