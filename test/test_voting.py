"""voting_cuda.ransac_vote: exactness, robustness, degenerate inputs, determinism, and the kernel."""

import math

import numpy as np
import pytest
import torch

from voting_cuda import VoteResult, ransac_vote
from voting_cuda import cuda_backend as cb
from voting_cuda.ransac import count_inliers, hypotheses, prepare

CENTERS = torch.tensor([[0.1, -0.05, 0.8], [0.0, 0.0, 0.5], [-0.2, 0.1, 1.2], [0.3, 0.2, 2.5]], dtype=torch.float64)


def gen(seed):
    return torch.Generator().manual_seed(seed)


def cloud(B=4, N=500, radius=0.05, seed=0):
    """Points on a shell around each centre, with exact unit vectors towards it."""
    g = gen(seed)
    offsets = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g, dtype=torch.float64), dim=-1)
    scale = radius * (0.3 + 0.7 * torch.rand(B, N, 1, generator=g, dtype=torch.float64))
    pts = CENTERS[:B, None] + offsets * scale
    return pts, -offsets


def closest_points_reference(p1, v1, p2, v2):
    """Common perpendicular by solving the 2x2 normal equations with numpy (not the code's closed form)."""
    A = np.array([[v1 @ v1, -(v1 @ v2)], [v1 @ v2, -(v2 @ v2)]])
    s, t = np.linalg.solve(A, [(p2 - p1) @ v1, (p2 - p1) @ v2])
    return (p1 + s * v1 + p2 + t * v2) / 2


def test_hypothesis_is_exact_for_skew_lines_at_any_angle():
    """Midpoint of the common perpendicular, checked against a numpy solve, from 5 to 175 degrees."""
    rng = np.random.default_rng(0)
    for angle in np.radians([5, 30, 60, 89, 90, 120, 175]):
        v1 = np.array([1.0, 0, 0])
        v2 = np.array([math.cos(angle), math.sin(angle), 0.0])
        p1, p2 = rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1 + [0, 0, 0.03]
        pts = torch.tensor(np.stack([p1, p2])[None])
        dirs = torch.tensor(np.stack([v1, v2])[None])
        prep = prepare(pts, dirs, None, 1, gen(0))
        h, ok = hypotheses(prep, torch.tensor([[[0, 1]]]))
        expected = closest_points_reference(p1, v1, p2, v2)
        assert ok.all()
        np.testing.assert_allclose((h[0, 0] + prep.offset[0]).numpy(), expected, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_noise_free_lines_give_the_exact_centre(dtype):
    pts, dirs = cloud()
    r = ransac_vote(pts.to(dtype), dirs.to(dtype), generator=gen(1))
    assert isinstance(r, VoteResult) and r.backend == "torch"
    assert (r.center.double() - CENTERS).norm(dim=-1).max() <= 1e-6
    assert r.center.dtype == dtype
    if dtype == torch.float64:
        assert (r.inlier_count == 500).all() and torch.allclose(r.inlier_ratio, torch.ones(4, dtype=dtype))
    assert not r.degenerate.any()
    assert (r.n_hypotheses == 128).all(), "all inliers: the first round meets the confidence"


def noisy(pts, dirs, noise_deg=1.0, outliers=0.5, seed=2):
    g = gen(seed)
    noise = torch.randn(dirs.shape, generator=g, dtype=torch.float64) * math.radians(noise_deg)
    noise = noise - (noise * dirs).sum(-1, keepdim=True) * dirs
    out = torch.nn.functional.normalize(dirs + noise, dim=-1)
    bad = torch.rand(dirs.shape[:2], generator=g) < outliers
    out[bad] = torch.nn.functional.normalize(torch.randn(int(bad.sum()), 3, generator=g, dtype=torch.float64), dim=-1)
    return out


def test_noise_and_half_outliers_within_5mm():
    pts, dirs = cloud(N=500, radius=0.08)
    r = ransac_vote(pts.float(), noisy(pts, dirs).float(), generator=gen(3))
    err = (r.center.double() - CENTERS).norm(dim=-1)
    assert err.max() <= 0.005, err
    assert ((r.inlier_ratio > 0.3) & (r.inlier_ratio < 0.7)).all()
    assert not r.degenerate.any()


def test_mask_excludes_points():
    pts, dirs = cloud(B=2, N=400)
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[:, 200:] = False
    dirs = dirs.clone()
    dirs[:, 200:] = -dirs[:, 200:]  # masked points point away: they would wreck the vote
    pts[:, 300:] = float("nan")  # and masked garbage must not leak NaN
    r = ransac_vote(pts, dirs, mask, generator=gen(4))
    assert (r.center - CENTERS[:2]).norm(dim=-1).max() < 1e-9
    assert (r.inlier_count == 200).all() and torch.allclose(r.inlier_ratio, torch.ones(2, dtype=torch.float64))


def test_degenerate_inputs_are_flagged_without_nan():
    pts, dirs = cloud(B=4, N=50)
    mask = torch.ones(4, 50, dtype=torch.bool)
    mask[0] = False  # all masked
    mask[1, 1:] = False  # one valid point
    dirs = dirs.clone()
    dirs[2] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # all parallel
    r = ransac_vote(pts, dirs, mask, generator=gen(5))
    assert r.degenerate.tolist() == [True, True, True, False]
    assert torch.isfinite(r.center).all() and torch.isfinite(r.inlier_ratio).all()
    assert r.n_hypotheses[:2].tolist() == [0, 0]
    torch.testing.assert_close(r.center[1], pts[1, 0])  # the lone valid point is the best guess left
    assert (r.center[3] - CENTERS[3]).norm() < 1e-9

    single = ransac_vote(pts[:1, :1], dirs[:1, :1])
    assert single.degenerate.item() and torch.isfinite(single.center).all()
    empty = ransac_vote(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3))
    assert empty.degenerate.all() and torch.equal(empty.center, torch.zeros(2, 3))
    none = ransac_vote(torch.zeros(0, 50, 3), torch.zeros(0, 50, 3))  # a frame with no detections
    assert none.center.shape == (0, 3) and none.inlier_count.shape == (0,)


def test_near_parallel_pairs_are_rejected():
    pts, _ = cloud(B=1, N=100)
    dirs = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) + 1e-5 * torch.randn(1, 100, 3, generator=gen(6),
                                                                                    dtype=torch.float64)  # fmt: skip
    r = ransac_vote(pts, dirs, generator=gen(7))
    assert r.degenerate.all() and torch.isfinite(r.center).all()


def test_deterministic_under_a_seeded_generator():
    pts, dirs = cloud(N=300, radius=0.08)
    d = noisy(pts, dirs, outliers=0.7)
    a = ransac_vote(pts, d, generator=gen(11))
    b = ransac_vote(pts, d, generator=gen(11))
    c = ransac_vote(pts, d, generator=gen(12))
    assert torch.equal(a.center, b.center) and torch.equal(a.inlier_count, b.inlier_count)
    assert not torch.equal(a.center, c.center)


def test_fresh_pairs_every_round():
    """The reference reused one set of pairs in every round; here no two rounds share their draws."""
    pts, dirs = cloud(B=1, N=1000)
    prep = prepare(pts, dirs, None, 20 * 128, gen(8))
    rounds = prep.pairs[0].reshape(20, 128, 2)
    assert (rounds[:, :, 0] != rounds[:, :, 1]).all()
    distinct = {tuple(r.flatten().tolist()) for r in rounds}
    assert len(distinct) == 20
    assert len(torch.unique(prep.pairs[0, :, 0])) > 900, "draws should cover the cloud"


def test_early_stop_and_full_budget():
    pts, dirs = cloud(B=1, N=1000, radius=0.08)
    hard = noisy(pts, dirs, outliers=0.9)
    full = ransac_vote(pts, hard, confidence=1.0, generator=gen(9))
    assert full.n_hypotheses.item() == 20 * 128
    easy = ransac_vote(pts, dirs, generator=gen(9))
    assert easy.n_hypotheses.item() == 128


def test_sequential_and_all_rounds_agree():
    """The CPU path stops round by round; evaluating every round then selecting must give the same."""
    from voting_cuda.ransac import _torch_counts_all, _torch_counts_sequential, finish

    pts, dirs = cloud(B=4, N=300, radius=0.08)
    prep = prepare(pts, noisy(pts, dirs, outliers=0.8), None, 20 * 64, gen(10))
    seq = finish(prep, _torch_counts_sequential(prep, 64, 20, 0.99, 0.99), 64, 0.99, 0.99, torch.float64, "torch")
    alls = finish(prep, _torch_counts_all(prep, 64, 20, 0.99), 64, 0.99, 0.99, torch.float64, "torch")
    for x, y in zip(seq, alls, strict=True):
        assert x == y if isinstance(x, str) else torch.equal(x, y)


def test_input_errors_are_clear():
    pts, dirs = cloud(B=1, N=10)
    with pytest.raises(ValueError, match="B x N x 3"):
        ransac_vote(pts[0], dirs[0])
    with pytest.raises(ValueError, match="directions shape"):
        ransac_vote(pts, dirs[:, :5])
    with pytest.raises(ValueError, match="inlier_threshold"):
        ransac_vote(pts, dirs, inlier_threshold=1.5)
    with pytest.raises(ValueError, match="confidence"):
        ransac_vote(pts, dirs, confidence=0.0)
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        ransac_vote(pts, dirs, backend="cuda")


# ---- the CUDA kernel ----

needs_nvcc = pytest.mark.skipif(cb.find_nvcc() is None, reason="nvcc is not installed on this machine")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(scope="module")
def kernel_lib(tmp_path_factory):
    import os

    os.environ.setdefault("RGBD_POSE_CACHE_DIR", str(tmp_path_factory.mktemp("cuda_cache")))
    return cb.load(cb.build())


@needs_nvcc
def test_nvcc_builds_and_caches_the_kernel(kernel_lib):
    first = cb.build()
    assert first.is_file() and first.stat().st_size > 0
    assert cb.build() == first, "second build must reuse the cache"
    assert kernel_lib.rgbd_vote_abi_version() == cb.ABI_VERSION


@needs_nvcc
def test_kernel_arithmetic_matches_torch_on_the_host(kernel_lib):
    """The kernel's __host__ __device__ math, run on the CPU, gives the torch path's exact counts."""
    pts, dirs = cloud(B=4, N=400, radius=0.08)
    mask = torch.rand(4, 400, generator=gen(13)) < 0.9
    prep = prepare(pts, noisy(pts, dirs, outliers=0.5), mask, 512, gen(14))
    h, ok = hypotheses(prep, prep.pairs)
    expected = count_inliers(prep, h, ok, 0.99)
    got = cb.count_hypotheses_host(prep, 0.99, kernel_lib)
    assert torch.equal(got, expected)
    assert (got > 0).any() and (got < 400).any()


def _check(device):
    """Kernel vs torch on ``device``, given the same pairs: same counts, centres within 1e-5 m."""
    pts, dirs = cloud(B=4, N=1000, radius=0.08)
    d = noisy(pts, dirs, outliers=0.5)
    p, v = pts.to(device).float(), d.to(device).float()
    gk = torch.Generator(device=device).manual_seed(15)
    gt = torch.Generator(device=device).manual_seed(15)
    k = ransac_vote(p, v, generator=gk, backend="cuda")
    t = ransac_vote(p, v, generator=gt, backend="torch")
    assert k.backend == "cuda" and t.backend == "torch"
    prep = prepare(p, v, None, 2560, torch.Generator(device=device).manual_seed(16))
    h, ok = hypotheses(prep, prep.pairs)
    assert torch.equal(cb.count_hypotheses(prep, 0.99), count_inliers(prep, h, ok, 0.99))
    assert torch.equal(k.inlier_count, t.inlier_count)
    assert (k.center - t.center).norm(dim=-1).max() <= 1e-5
    assert (k.center.double().cpu() - CENTERS).norm(dim=-1).max() <= 0.005


@needs_cuda
@needs_nvcc
def test_kernel_matches_torch_cuda():
    _check(torch.device("cuda"))


@needs_cuda
def test_torch_path_on_gpu_matches_cpu():
    pts, dirs = cloud(B=4, N=500)
    cpu = ransac_vote(pts, dirs, generator=gen(17), backend="torch")
    gpu = ransac_vote(pts.cuda(), dirs.cuda(), generator=gen(17), backend="torch")
    assert (gpu.center.cpu() - cpu.center).norm(dim=-1).max() < 1e-9
