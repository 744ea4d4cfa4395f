"""Pose network, segmentation network and instance extraction."""

import numpy as np
import pytest
import torch
from synthetic_pose import samples

from model import build_pose_net, build_seg_net, extract_instances, quaternion_to_matrix, rotation_anchors
from model.inference.crops import collate, crop_square, make_pose_input, mask_box

torch.manual_seed(0)


def lite(**kw):
    return build_pose_net("lite", **kw)


def batch_for(net, n=3, n_objects=1, seed=0):
    s = samples(n, net.cfg.n_points, net.cfg.crop_size, n_objects=n_objects, seed=seed)
    return s["rgb"], s["points"], s["choose"], s["obj_idx"]


def test_forward_shapes_and_ranges_mixed_classes():
    net = lite(n_objects=3).eval()
    rgb, pts, choose, _ = batch_for(net, 4)
    obj = torch.tensor([2, 0, 1, 2])
    out = net(rgb, pts, choose, obj)
    assert out.quats.shape == (4, 60, 4) and out.sigma.shape == (4, 60)
    assert out.directions.shape == (4, net.cfg.n_points, 3)
    torch.testing.assert_close(out.quats.norm(dim=-1), torch.ones(4, 60))
    torch.testing.assert_close(out.directions.norm(dim=-1), torch.ones(4, net.cfg.n_points))
    assert ((out.sigma > 0) & (out.sigma < 1)).all()
    torch.testing.assert_close(out.sigma, torch.sigmoid(out.sigma_logits))


def test_zero_deviation_gives_exactly_the_anchors():
    """R_i = dR_i @ anchor_i: with the deviation head silenced, the predictions are the anchors."""
    for n in (12, 24, 60):
        net = lite(n_anchors=n).eval()
        torch.nn.init.zeros_(net.q_head[-1].weight)
        torch.nn.init.zeros_(net.q_head[-1].bias)
        out = net(*batch_for(net, 2))
        torch.testing.assert_close(out.quats, rotation_anchors(n).expand(2, n, 4))


def test_deviation_composes_on_the_left():
    """A fixed deviation dq applied to every anchor yields dq * anchor (not anchor * dq)."""
    from model import quaternion_multiply

    net = lite().eval()
    dq = torch.nn.functional.normalize(torch.tensor([0.9, 0.3, -0.2, 0.1]), dim=0)
    torch.nn.init.zeros_(net.q_head[-1].weight)
    with torch.no_grad():
        net.q_head[-1].bias.copy_((dq - torch.tensor([1.0, 0, 0, 0])).repeat(60))
    out = net(*batch_for(net, 1))
    torch.testing.assert_close(out.quats[0], quaternion_multiply(dq.expand(60, 4), rotation_anchors(60)))
    assert not torch.allclose(out.quats[0], quaternion_multiply(rotation_anchors(60), dq.expand(60, 4)))


def test_results_do_not_depend_on_the_rest_of_the_batch():
    net = lite(n_objects=2).eval()
    rgb, pts, choose, _ = batch_for(net, 3)
    obj = torch.tensor([1, 0, 1])
    together = net(rgb, pts, choose, obj)
    for i in range(3):
        alone = net(rgb[i : i + 1], pts[i : i + 1], choose[i : i + 1], obj[i : i + 1])
        torch.testing.assert_close(alone.quats[0], together.quats[i], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(alone.directions[0], together.directions[i], atol=1e-5, rtol=1e-4)


def test_class_rows_are_selected_by_obj_idx():
    net = lite(n_objects=2).eval()
    rgb, pts, choose, _ = batch_for(net, 1)
    a = net(rgb, pts, choose, torch.tensor([0]))
    b = net(rgb, pts, choose, torch.tensor([1]))
    assert not torch.allclose(a.directions, b.directions) and not torch.allclose(a.sigma, b.sigma)


def test_predict_picks_the_lowest_sigma_anchor():
    net = lite()
    net.train()
    args = batch_for(net, 3)
    p = net.predict(*args)
    assert net.training, "predict must restore the training flag"
    out = net.eval()(*args)
    assert torch.equal(p.anchor, out.sigma.argmin(1))
    torch.testing.assert_close(p.R, quaternion_to_matrix(out.quats[torch.arange(3), p.anchor]))
    torch.testing.assert_close(p.R @ p.R.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-5, rtol=0)
    assert p.sigma.shape == (3, 60) and p.directions.shape == out.directions.shape


def test_ablation_switches():
    reg = lite(rotation="regression").eval()
    out = reg(*batch_for(reg, 2))
    assert out.quats.shape == (2, 1, 4)
    shared = lite(shared_global=True)
    assert shared.r_trunk is None
    assert sum(p.numel() for p in shared.parameters()) < sum(p.numel() for p in lite().parameters())
    assert lite(n_anchors=24).anchors.shape == (24, 4)


def test_paper_config_is_the_published_size():
    net = build_pose_net("paper", n_objects=13)
    c = net.cfg
    assert (c.n_points, c.k, c.edge, c.color_fuse) == (500, 16, (64, 64, 128), (64, 128))
    assert (c.trunk, c.head) == ((256, 1024), (512, 256, 128))
    assert c.color.widths == (64, 128, 256, 512) and c.color.bins == (1, 2, 3, 6)
    assert (c.color.psp_channels, c.color.psp_out) == (512, 1024)
    assert (c.color.decoder, c.color.out_channels) == ((256, 64, 64), 32)
    assert net.q_head[-1].out_features == 60 * 4 * 13 and net.s_head[-1].out_features == 60 * 13
    assert net.t_head[0].in_channels == 128 + 1024  # [point_feat, global] = 1152
    feats = net.color.eval()(torch.randn(1, 3, 64, 64))
    assert feats.shape == (1, 32, 64, 64), "32-d features at crop resolution"


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="n_anchors must be 12, 24 or 60"):
        build_pose_net("lite", n_anchors=30)
    with pytest.raises(ValueError, match="config 'huge'"):
        build_pose_net("huge")
    net = lite(n_objects=2).eval()
    rgb, pts, choose, _ = batch_for(net, 1)
    with pytest.raises(ValueError, match=r"obj_idx \[2\] outside 0..1"):
        net(rgb, pts, choose, torch.tensor([2]))
    with pytest.raises(ValueError, match="must be divisible by 8"):
        net.color(torch.randn(1, 3, 60, 60))


# ---- crops ----


def test_crop_square_rounds_up_and_stays_inside():
    # longer side 50 -> 80, centred on the box centre (115, 125)
    assert crop_square((100, 100, 130, 150), 640, 480) == (75, 85, 155, 165)
    assert crop_square((0, 0, 10, 10), 640, 480) == (0, 0, 40, 40)  # shifted back inside
    assert crop_square((600, 440, 640, 480), 640, 480) == (600, 440, 640, 480)
    assert crop_square((0, 0, 640, 480), 640, 480) == (80, 0, 560, 480)  # never larger than the image


def test_make_pose_input_backprojects_and_chooses_the_right_pixels():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    depth = np.zeros((480, 640), np.float32)
    mask = np.zeros((480, 640), bool)
    mask[200:260, 300:340] = True
    depth[200:260, 300:340] = 0.8
    depth[210, 310] = 0.0  # a hole inside the mask is skipped
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[200:260, 300:340] = (255, 0, 0)
    inp = make_pose_input(rgb, depth, K, mask, n_points=100, crop_size=64)
    assert inp.points.shape == (100, 3) and inp.n_valid == 60 * 40 - 1
    np.testing.assert_allclose(inp.points[:, 2], 0.8)
    u = inp.points[:, 0] * 500 / 0.8 + 320
    v = inp.points[:, 1] * 500 / 0.8 + 240
    assert (u >= 300).all() and (u < 340).all() and (v >= 200).all() and (v < 260).all()
    # the chosen crop pixels are red: the object, not the background
    red = inp.rgb[0].reshape(-1)[inp.choose]
    assert (red > 2.0).all()  # (1 - 0.485) / 0.229 = 2.25 for a red pixel
    few = make_pose_input(rgb, depth, K, mask & (np.arange(640) < 302)[None], n_points=500, crop_size=64)
    assert few.points.shape == (500, 3) and few.n_valid < 500  # wrap-padded
    with pytest.raises(ValueError, match="pixels with mask and valid depth"):
        make_pose_input(rgb, np.zeros_like(depth), K, mask, n_points=10, crop_size=64)
    batch = collate([inp, inp], [0, 1])
    assert batch.rgb.shape == (2, 3, 64, 64) and batch.obj_idx.tolist() == [0, 1]
    assert mask_box(mask) == (300, 200, 340, 260)


# ---- segmentation ----


@pytest.mark.parametrize("config", ["lite", "paper"])
def test_segnet_logits_any_size(config):
    net = build_seg_net(config, n_classes=4).eval()
    with torch.no_grad():
        out = net(torch.randn(2, 3, 97, 131))
    assert out.shape == (2, 4, 97, 131)


def test_segnet_uses_pooling_indices():
    net = build_seg_net("lite", n_classes=3)
    calls = []
    handle = torch.nn.functional.max_unpool2d
    try:
        torch.nn.functional.max_unpool2d = lambda *a, **k: calls.append(1) or handle(*a, **k)
        net.eval()(torch.randn(1, 3, 64, 64))
    finally:
        torch.nn.functional.max_unpool2d = handle
    assert len(calls) == len(net.cfg.stages)


def test_extract_instances_splits_components_and_filters_small_ones():
    logits = torch.full((3, 60, 80), -5.0)
    logits[0] = 5.0  # background everywhere
    logits[1, 5:25, 5:25], logits[0, 5:25, 5:25] = 5.0, -5.0  # class 1, instance A (400 px)
    logits[1, 30:50, 40:70], logits[0, 30:50, 40:70] = 2.0, -5.0  # class 1, instance B (600 px)
    logits[2, 5:15, 50:60], logits[0, 5:15, 50:60] = 5.0, -5.0  # class 2 (100 px)
    logits[2, 55:58, 0:3], logits[0, 55:58, 0:3] = 5.0, -5.0  # class 2 speck (9 px) -> filtered
    inst = extract_instances(logits, min_area=50)
    assert sorted((i.class_id, i.box, i.area) for i in inst) == [
        (1, (5, 5, 25, 25), 400),
        (1, (40, 30, 70, 50), 600),
        (2, (50, 5, 60, 15), 100),
    ]
    p_a = torch.softmax(logits[:, 10, 10], 0)[1].item()
    by_box = {i.box: i for i in inst}
    assert by_box[(5, 5, 25, 25)].score == pytest.approx(p_a, rel=1e-5)
    assert by_box[(40, 30, 70, 50)].score < by_box[(5, 5, 25, 25)].score
    assert [i.score for i in inst] == sorted((i.score for i in inst), reverse=True)
    assert inst[0].mask.dtype == bool and inst[0].mask.sum() == inst[0].area
    assert extract_instances(logits, min_area=50, classes=[2])[0].class_id == 2


def _logits(labels: np.ndarray, sure: np.ndarray, n_classes: int) -> torch.Tensor:
    """Logits whose argmax is ``labels``; pixels where ``sure`` is False get probability ~0.5 for their label."""
    z = torch.full((n_classes, *labels.shape), -6.0)
    lab = torch.from_numpy(labels)
    z.scatter_(0, lab[None], torch.where(torch.from_numpy(sure), 6.0, 0.0)[None])
    runner_up = torch.where(lab == 1, 2, 1)  # the unsure pixels' second choice, nearly as likely
    z.scatter_(0, runner_up[None], torch.where(torch.from_numpy(sure), -6.0, -0.1)[None])
    return z


def test_extract_instances_joins_unsure_patches_and_splits_sure_neighbours():
    labels = np.zeros((60, 80), np.int64)
    sure = np.ones((60, 80), bool)
    labels[5:35, 5:35] = 1  # one object, class 1 (900 px) ...
    labels[5:15, 5:15] = 2  # ... with an unsure class-2 patch (100 px) inside its region
    sure[5:15, 5:15] = False
    labels[40:55, 5:45] = 3  # a sure class 3 object (600 px) touching a sure class 1 one (450 px)
    labels[40:55, 45:75] = 1
    inst = extract_instances(_logits(labels, sure, 4), min_area=50)
    got = sorted((i.class_id, i.box, i.area) for i in inst)
    assert got == [(1, (5, 5, 35, 35), 900), (1, (45, 40, 75, 55), 450), (3, (5, 40, 45, 55), 600)]
    # min_conf=0: every class with enough pixels is an object, the per-label behaviour
    per_label = extract_instances(_logits(labels, sure, 4), min_area=50, min_conf=0.0)
    assert sorted((i.class_id, i.area) for i in per_label) == [(1, 450), (1, 800), (2, 100), (3, 600)]
    assert all(i.mask.sum() == i.area and i.mask.dtype == bool for i in inst)


def test_depth_normals_of_a_tilted_plane():
    from model.inference.segnet import depth_normals

    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    u = np.mgrid[0:48, 0:64][1].astype(np.float64)
    # the plane z = 1 + 0.5 x (x = (u - cx) z / fx): its normal is (-0.5, 0, 1) / |.|
    z = 1.0 / (1.0 - 0.5 * (u - 32) / 500.0)
    n = depth_normals(z.astype(np.float32), K)
    expected = np.array([-0.5, 0.0, 1.0]) / np.sqrt(1.25)
    centre = n[:, 20:28, 28:36].reshape(3, -1)
    assert np.allclose(centre, expected[:, None], atol=0.01)
    z_hole = z.copy()
    z_hole[10, 10] = 0.0  # no depth: unknown, and so are its neighbours' differences
    z_hole[:, 50:] += 0.3  # a 30 cm step: the silhouette's pixels are unknown, not a steep slope
    n2 = depth_normals(z_hole.astype(np.float32), K)
    assert not n2[:, 10, 10].any() and not n2[:, 10, 11].any() and not n2[:, 5, 49:51].any()
    assert np.allclose(np.linalg.norm(n2[:, 30, 60]), 1.0)
    # a mirrored image has mirrored normals (the training flip relies on it)
    K_mirror = np.array([[500.0, 0, 31], [0, 500.0, 24], [0, 0, 1]])  # cx of the mirrored image: W - 1 - cx
    m = depth_normals(np.ascontiguousarray(z[:, ::-1]).astype(np.float32), K_mirror)
    assert np.allclose(m[0, :, ::-1][2:-2, 2:-2], -n[0][2:-2, 2:-2], atol=1e-4)
    assert np.allclose(m[2, :, ::-1][2:-2, 2:-2], n[2][2:-2, 2:-2], atol=1e-4)


def test_smoothed_normals_keep_a_plane_and_survive_sensor_noise():
    """window w: the same normal on a clean plane, holes filled from their neighbours, and against
    structured-light-like disparity noise an error of a few degrees where neighbours' differences give ~50."""
    from model.inference.segnet import depth_normals
    from model.offline.sensor import _structured_light

    K = np.array([[600.0, 0, 80], [0, 600.0, 60], [0, 0, 1]])
    u = np.mgrid[0:120, 0:160][1].astype(np.float64)
    z = (0.7 / (1.0 - 0.5 * (u - 80) / 600.0)).astype(np.float32)
    expected = np.array([-0.5, 0.0, 1.0]) / np.sqrt(1.25)
    clean = depth_normals(z, K, window=3)  # the small-angle form is exact near the optical axis
    assert np.allclose(clean[:, 50:70, 70:90].reshape(3, -1), expected[:, None], atol=0.01)
    holed = z.copy()
    holed[50, 50] = 0.0
    n = depth_normals(holed, K, window=3)
    assert not n[:, 50, 50].any() and np.allclose(n[:, 50, 52], expected, atol=0.01)  # unknown stays unknown
    noisy = _structured_light(z, np.random.default_rng(0), fx=600.0, k=1.0)

    def median_error(n):
        n = n[:, 40:80, 60:100]
        ok = np.abs(n).sum(0) > 0
        return np.degrees(np.median(np.arccos(np.clip(np.einsum("chw,c->hw", n, expected)[ok], -1, 1))))

    assert median_error(depth_normals(noisy, K)) > 25
    assert median_error(depth_normals(noisy, K, window=3)) < 6
    with pytest.raises(ValueError, match="window must be >= 0"):
        depth_normals(z, K, window=-1)


def test_segnet_with_normals_takes_depth_and_says_so_without_it():
    from model.inference.segnet import seg_input

    net = build_seg_net("lite", n_classes=3, depth_input="normals").eval()
    assert net.cfg.in_channels == 6
    rgb = np.zeros((48, 64, 3), np.uint8)
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    x = seg_input(net.cfg, rgb, np.full((48, 64), 0.7, np.float32), K)
    assert x.shape == (6, 48, 64) and np.allclose(x[3:], np.array([0, 0, 1.0])[:, None, None])
    with torch.no_grad():
        assert net(torch.from_numpy(x)[None]).shape == (1, 3, 48, 64)
    with pytest.raises(ValueError, match="takes depth"):
        seg_input(net.cfg, rgb)
    with pytest.raises(ValueError, match="depth_input"):
        build_seg_net("lite", n_classes=3, depth_input="disparity")


def test_knn_skips_copies_of_wrap_padded_points():
    """A 5-point cloud wrap-padded to 40: no point's neighbours are its own copies (zero edges)."""
    from model.inference.posenet import knn

    base = torch.randn(1, 5, 3)
    cloud = base.repeat(1, 8, 1)
    idx = knn(cloud, 16)[0]
    for i in range(40):
        assert idx[i, 0] == i
        assert all(int(j) % 5 != i % 5 for j in idx[i, 1:16]), "a copy of the point itself is a neighbour"
