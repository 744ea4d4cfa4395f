"""voting_cuda.ransac_vote: exactness, robustness, degenerate inputs, determinism, and the kernel.

The robustness cases run on every backend through one fixture, ``vote`` (as pytorch3d's csrc op tests do):
the torch path on the CPU, the CUDA kernel's arithmetic run on the CPU (``rgbd_vote_count_host``, needs nvcc
only), the torch path on CUDA and the CUDA kernel. Every backend is given the same seeded CPU generator, so
all draw the same pairs (ransac.py: the pairs are drawn up front, on the generator's device), and each result
is checked against the torch CPU path's: the same flags, counts and hypotheses, the same centre to rounding.
"""

import contextlib
import math
from unittest import mock

import numpy as np
import pytest
import torch

import voting_cuda.ransac as ransac_module
from voting_cuda import VoteResult, ransac_vote
from voting_cuda import cuda_backend as cb
from voting_cuda.ransac import count_inliers, hypotheses, prepare

CENTERS = torch.tensor([[0.1, -0.05, 0.8], [0.0, 0.0, 0.5], [-0.2, 0.1, 1.2], [0.3, 0.2, 2.5]], dtype=torch.float64)
FULL_BUDGET = 20 * 128  # max_rounds * hyps_per_round, the defaults
NAN, INF = float("nan"), float("inf")


def gen(seed):
    return torch.Generator().manual_seed(seed)


def cloud(B=4, N=500, radius=0.05, seed=0):
    """Points on a shell around each centre, with exact unit vectors towards it."""
    g = gen(seed)
    offsets = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g, dtype=torch.float64), dim=-1)
    scale = radius * (0.3 + 0.7 * torch.rand(B, N, 1, generator=g, dtype=torch.float64))
    pts = CENTERS[:B, None] + offsets * scale
    return pts, -offsets


def noisy(pts, dirs, noise_deg=1.0, outliers=0.5, seed=2):
    g = gen(seed)
    noise = torch.randn(dirs.shape, generator=g, dtype=torch.float64) * math.radians(noise_deg)
    noise = noise - (noise * dirs).sum(-1, keepdim=True) * dirs
    out = torch.nn.functional.normalize(dirs + noise, dim=-1)
    bad = torch.rand(dirs.shape[:2], generator=g) < outliers
    out[bad] = torch.nn.functional.normalize(torch.randn(int(bad.sum()), 3, generator=g, dtype=torch.float64), dim=-1)
    return out


DTYPES = pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])


def centre_tol(dtype):
    """Centre tolerance between backends and to an exact answer: float64 rounding, or float32's output cast."""
    return 1e-9 if dtype == torch.float64 else 1e-6


# ---- the backends ----

needs_nvcc = pytest.mark.skipif(cb.find_nvcc() is None, reason="nvcc is not installed on this machine")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available())")

BACKENDS = [
    pytest.param("torch-cpu", id="torch-cpu"),
    pytest.param("kernel-host", marks=needs_nvcc, id="kernel-host"),  # the kernel's __host__ __device__ math
    pytest.param("torch-cuda", marks=needs_cuda, id="torch-cuda"),
    pytest.param("cuda-kernel", marks=[needs_cuda, needs_nvcc], id="cuda-kernel"),
]
KERNEL_BACKENDS = [p for p in BACKENDS if p.values[0] in ("kernel-host", "cuda-kernel")]


@pytest.fixture(scope="module")
def kernel_lib(tmp_path_factory):
    import os

    os.environ.setdefault("RGBD_POSE_CACHE_DIR", str(tmp_path_factory.mktemp("cuda_cache")))
    return cb.load(cb.build())


def _on_cpu(r: VoteResult) -> VoteResult:
    return VoteResult(*(x.cpu() if isinstance(x, torch.Tensor) else x for x in r))


class Voter:
    """``ransac_vote`` on one backend: inputs moved to its device, the pairs drawn from a seeded CPU generator
    (the same draws on every backend), the result brought back to the CPU and checked against the torch CPU
    path's on the same inputs: identical flags, counts, ratios and hypothesis counts, centres to rounding."""

    def __init__(self, name: str, lib=None):
        self.name = name
        self.lib = lib
        self.device = torch.device("cuda" if name in ("torch-cuda", "cuda-kernel") else "cpu")
        self.host_kernel_calls = 0

    def __repr__(self):
        return f"Voter({self.name})"

    @contextlib.contextmanager
    def _counting_with_the_host_kernel(self):
        """ransac_vote on the CPU, its inlier counting done by the kernel's host build (rgbd_vote_count_host)."""

        def host_counts(prep, hyps_per_round, max_rounds, theta, confidence):
            self.host_kernel_calls += 1
            return cb.count_hypotheses_host(prep, theta, self.lib)

        with mock.patch.object(ransac_module, "_torch_counts_sequential", host_counts):
            yield

    def _run(self, name, points, dirs, mask, seed, kw) -> VoteResult:
        dev = self.device if name == self.name else torch.device("cpu")
        move = lambda t: None if t is None else t.to(dev)  # noqa: E731
        patch = self._counting_with_the_host_kernel() if name == "kernel-host" else contextlib.nullcontext()
        with patch:
            r = ransac_vote(
                move(points),
                move(dirs),
                move(mask),
                generator=gen(seed),
                backend="cuda" if name == "cuda-kernel" else "torch",
                **kw,
            )
        assert r.center.device.type == dev.type
        return _on_cpu(r)

    def __call__(self, points, dirs, mask=None, *, seed=0, **kw) -> VoteResult:
        calls = self.host_kernel_calls
        r = self._run(self.name, points, dirs, mask, seed, kw)
        assert r.center.dtype == points.dtype and r.center.shape == (points.shape[0], 3)
        if points.shape[0] and points.shape[1]:  # (empty inputs return before any backend runs)
            assert r.backend == ("cuda" if self.name == "cuda-kernel" else "torch")
            if self.name == "kernel-host":
                assert self.host_kernel_calls == calls + 1, "the host kernel did not count this vote"
        if self.name != "torch-cpu":
            ref = self._run("torch-cpu", points, dirs, mask, seed, kw)
            assert torch.equal(r.degenerate, ref.degenerate), (r.degenerate, ref.degenerate)
            assert torch.equal(r.inlier_count, ref.inlier_count), (r.inlier_count, ref.inlier_count)
            assert torch.equal(r.n_hypotheses, ref.n_hypotheses), (r.n_hypotheses, ref.n_hypotheses)
            assert torch.equal(r.inlier_ratio, ref.inlier_ratio)
            torch.testing.assert_close(r.center, ref.center, atol=centre_tol(points.dtype), rtol=0)
        return r

    def kernel_counts(self, prep, theta):
        """The kernel's raw B x K counts for prepared inputs (kernel backends only)."""
        if self.name == "kernel-host":
            return cb.count_hypotheses_host(prep, theta, self.lib)
        assert self.name == "cuda-kernel", self.name
        return cb.count_hypotheses(prep, theta)


@pytest.fixture(params=BACKENDS)
def vote(request):
    """One backend of ransac_vote (see Voter); the CUDA ones skip without a GPU, the kernel ones without nvcc.
    Where nvcc (and a GPU) are there, a kernel that does not build, load or see the GPU fails the test."""
    name = request.param
    lib = request.getfixturevalue("kernel_lib") if name in ("kernel-host", "cuda-kernel") else None
    if name == "cuda-kernel":
        assert cb.available(), f"the CUDA voting kernel is unavailable on a CUDA machine: {cb.unavailable_reason()}"
    return Voter(name, lib)


# ---- hypotheses and pair draws (backend-independent: shared Python code) ----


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


def test_fresh_pairs_every_round():
    """The reference reused one set of pairs in every round; here no two rounds share their draws."""
    pts, dirs = cloud(B=1, N=1000)
    prep = prepare(pts, dirs, None, 20 * 128, gen(8))
    rounds = prep.pairs[0].reshape(20, 128, 2)
    assert (rounds[:, :, 0] != rounds[:, :, 1]).all()
    distinct = {tuple(r.flatten().tolist()) for r in rounds}
    assert len(distinct) == 20
    assert len(torch.unique(prep.pairs[0, :, 0])) > 900, "draws should cover the cloud"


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
    with pytest.raises(ValueError, match="backend must be"):
        ransac_vote(pts, dirs, backend="gpu")


# ---- exactness and robustness, on every backend ----


@DTYPES
def test_noise_free_lines_give_the_exact_centre(vote, dtype):
    pts, dirs = cloud()
    r = vote(pts.to(dtype), dirs.to(dtype), seed=1)
    assert isinstance(r, VoteResult)
    assert (r.center.double() - CENTERS).norm(dim=-1).max() <= 1e-6
    assert (r.inlier_count == 500).all() and torch.equal(r.inlier_ratio, torch.ones(4, dtype=dtype))
    assert not r.degenerate.any()
    assert (r.n_hypotheses == 128).all(), "all inliers: the first round meets the confidence"


def test_noise_and_half_outliers_within_5mm(vote):
    pts, dirs = cloud(N=500, radius=0.08)
    r = vote(pts.float(), noisy(pts, dirs).float(), seed=3)
    err = (r.center.double() - CENTERS).norm(dim=-1)
    assert err.max() <= 0.005, err
    assert ((r.inlier_ratio > 0.3) & (r.inlier_ratio < 0.7)).all()
    assert not r.degenerate.any()


def test_mask_excludes_points(vote):
    pts, dirs = cloud(B=2, N=400)
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[:, 200:] = False
    dirs = dirs.clone()
    dirs[:, 200:] = -dirs[:, 200:]  # masked points point away: they would wreck the vote
    pts[:, 300:] = NAN  # and masked garbage must not leak NaN
    r = vote(pts, dirs, mask, seed=4)
    assert (r.center - CENTERS[:2]).norm(dim=-1).max() < 1e-9
    assert (r.inlier_count == 200).all() and torch.equal(r.inlier_ratio, torch.ones(2, dtype=torch.float64))
    assert not r.degenerate.any()


@DTYPES
def test_non_finite_and_zero_inputs_are_ignored_without_a_mask(vote, dtype):
    """NaN or inf in a point or a direction, or a zero direction: the point is invalid whatever the mask says;
    an instance with nothing finite is degenerate at 0. No NaN reaches the output."""
    pts, dirs = cloud(B=3, N=400)
    dirs = dirs.clone()
    pts[:2, :60] = NAN
    dirs[:2, 60:100, 0] = NAN  # one component is enough
    pts[:2, 100:120, 1] = INF
    dirs[:2, 120:140, 2] = -INF
    dirs[:2, 140:160] = 0.0
    pts[2] = NAN
    everything = torch.ones(3, 400, dtype=torch.bool)
    for mask in (None, everything):  # a mask that lets everything through does not make NaN valid
        r = vote(pts.to(dtype), dirs.to(dtype), mask, seed=18)
        assert torch.isfinite(r.center).all() and torch.isfinite(r.inlier_ratio).all()
        assert r.degenerate.tolist() == [False, False, True]
        assert (r.center[:2].double() - CENTERS[:2]).norm(dim=-1).max() <= centre_tol(dtype)
        assert r.inlier_count.tolist() == [240, 240, 0] and r.inlier_ratio.tolist() == [1.0, 1.0, 0.0]
        assert torch.equal(r.center[2], torch.zeros(3, dtype=dtype)) and r.n_hypotheses[2] == 0


def test_degenerate_inputs_are_flagged_without_nan(vote):
    pts, dirs = cloud(B=4, N=50)
    mask = torch.ones(4, 50, dtype=torch.bool)
    mask[0] = False  # all masked
    mask[1, 1:] = False  # one valid point
    dirs = dirs.clone()
    dirs[2] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # all parallel
    r = vote(pts, dirs, mask, seed=5)
    assert r.degenerate.tolist() == [True, True, True, False]
    assert torch.isfinite(r.center).all() and torch.isfinite(r.inlier_ratio).all()
    assert r.n_hypotheses.tolist() == [0, 0, FULL_BUDGET, 128], "no pair / no pair / every pair rejected / found"
    assert r.inlier_count[:3].tolist() == [0, 0, 0] and r.inlier_ratio[:3].tolist() == [0.0, 0.0, 0.0]
    assert torch.equal(r.center[0], torch.zeros(3, dtype=torch.float64)), "no valid point: 0"
    torch.testing.assert_close(r.center[1], pts[1, 0])  # the lone valid point is the best guess left
    torch.testing.assert_close(r.center[2], pts[2].mean(0), atol=1e-12, rtol=0)  # no hypothesis: the mean
    assert (r.center[3] - CENTERS[3]).norm() < 1e-9

    single = vote(pts[:1, :1], dirs[:1, :1])
    assert single.degenerate.item() and torch.equal(single.center[0], pts[0, 0]) and single.n_hypotheses.item() == 0
    empty = vote(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3))
    assert empty.degenerate.all() and torch.equal(empty.center, torch.zeros(2, 3))
    assert empty.inlier_count.tolist() == [0, 0] and empty.n_hypotheses.tolist() == [0, 0]
    none = vote(torch.zeros(0, 50, 3), torch.zeros(0, 50, 3))  # a frame with no detections
    assert none.center.shape == (0, 3) and none.inlier_count.shape == (0,) and none.degenerate.shape == (0,)


def test_two_lines_meeting_at_the_centre_are_enough(vote):
    """The fewest points that can vote: two non-parallel lines through the centre give it exactly."""
    c = CENTERS[0]
    v = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], dtype=torch.float64), dim=-1)
    pts = (c - 0.05 * v)[None]
    r = vote(pts, v[None], seed=19)
    assert not r.degenerate.item() and r.inlier_count.item() == 2 and r.n_hypotheses.item() == 128
    assert (r.center[0] - c).norm() < 1e-12


def test_coincident_points(vote):
    """Every point at the same place. With directions spread out, every line passes through it: that point,
    not degenerate, all inliers (h == p counts). With one direction too, every pair is parallel: degenerate, at
    the valid-point mean, which is the point. (The point is dyadic so that centring leaves exact zeros.)"""
    N = 64
    pts = torch.tensor([0.5, -0.25, 1.0], dtype=torch.float64).expand(2, N, 3).clone()
    dirs = torch.nn.functional.normalize(torch.randn(2, N, 3, generator=gen(20), dtype=torch.float64), dim=-1)
    dirs[1] = dirs[1, 0]
    r = vote(pts, dirs, seed=21)
    assert r.degenerate.tolist() == [False, True] and torch.isfinite(r.center).all()
    assert torch.equal(r.center, pts[:, 0])
    assert r.inlier_count.tolist() == [N, 0] and r.n_hypotheses.tolist() == [128, FULL_BUDGET]


def test_near_parallel_and_antiparallel_pairs_are_rejected(vote):
    """Lines within ~0.06 degrees of parallel (either sense) never intersect well: every pair is rejected, the
    whole budget is spent, and the result is degenerate at the valid-point mean."""
    pts, _ = cloud(B=2, N=100)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    near = z + 1e-5 * torch.randn(100, 3, generator=gen(6), dtype=torch.float64)
    sense = torch.where(torch.rand(100, 1, generator=gen(22)) < 0.5, -1.0, 1.0).double()
    dirs = torch.stack([near, sense * z])  # near-parallel; exactly parallel and anti-parallel
    r = vote(pts, dirs, seed=7)
    assert r.degenerate.tolist() == [True, True] and torch.isfinite(r.center).all()
    torch.testing.assert_close(r.center, pts.mean(1), atol=1e-12, rtol=0)
    assert r.n_hypotheses.tolist() == [FULL_BUDGET, FULL_BUDGET] and r.inlier_count.tolist() == [0, 0]


def test_parallel_lines_among_true_ones_do_not_move_the_centre(vote):
    """70 % of the lines parallel or anti-parallel to one axis, each pointing away from the centre (never an
    inlier): their pairs are rejected, their pairs with true lines vote for nothing, the centre stays exact."""
    pts, dirs = cloud(B=1, N=400)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    parallel = torch.rand(1, 400, generator=gen(23)) < 0.7
    away = torch.where(((pts - CENTERS[0]) @ z >= 0)[..., None], z, -z)
    dirs = torch.where(parallel[..., None], away, dirs)
    r = vote(pts, dirs, seed=24)
    assert not r.degenerate.item()
    assert (r.center[0] - CENTERS[0]).norm() < 1e-9
    assert r.inlier_count.item() == int((~parallel).sum()) and 100 < r.inlier_count.item() < 160


def test_deterministic_under_a_seeded_generator(vote):
    pts, dirs = cloud(N=300, radius=0.08)
    d = noisy(pts, dirs, outliers=0.7)
    a = vote(pts, d, seed=11)
    b = vote(pts, d, seed=11)
    c = vote(pts, d, seed=12)
    assert torch.equal(a.center, b.center) and torch.equal(a.inlier_count, b.inlier_count)
    assert not torch.equal(a.center, c.center)


def test_early_stop_and_full_budget(vote):
    pts, dirs = cloud(B=1, N=1000, radius=0.08)
    hard = noisy(pts, dirs, outliers=0.9)
    full = vote(pts, hard, confidence=1.0, seed=9)
    assert full.n_hypotheses.item() == FULL_BUDGET
    easy = vote(pts, dirs, seed=9)
    assert easy.n_hypotheses.item() == 128


# ---- the CUDA kernel ----


@needs_nvcc
def test_nvcc_builds_and_caches_the_kernel(kernel_lib):
    first = cb.build()
    assert first.is_file() and first.stat().st_size > 0
    assert cb.build() == first, "second build must reuse the cache"
    assert kernel_lib.rgbd_vote_abi_version() == cb.ABI_VERSION


@pytest.mark.parametrize("vote", KERNEL_BACKENDS, indirect=True)
def test_kernel_counts_equal_the_torch_counts(vote):
    """The kernel's raw counts equal the torch path's for the same pairs (on the host: its __host__ __device__
    math on the CPU); the whole vote then agrees with the torch path on the same device and generator."""
    pts, dirs = cloud(B=4, N=400, radius=0.08)
    mask = torch.rand(4, 400, generator=gen(13)) < 0.9
    dev = vote.device
    p, v, m = pts.to(dev), noisy(pts, dirs, outliers=0.5).to(dev), mask.to(dev)
    prep = prepare(p, v, m, 600, torch.Generator(device=dev).manual_seed(14))  # 600: a partial last block
    h, ok = hypotheses(prep, prep.pairs)
    expected = count_inliers(prep, h, ok, 0.99)
    got = vote.kernel_counts(prep, 0.99)
    assert torch.equal(got, expected)
    assert (got > 0).any() and (got < 400).any() and (got == -1).sum() < got.numel()

    if dev.type == "cuda":  # the whole vote, pairs drawn by a CUDA generator
        pf, vf = p.float(), v.float()
        k = ransac_vote(pf, vf, m, generator=torch.Generator(device=dev).manual_seed(15), backend="cuda")
        t = ransac_vote(pf, vf, m, generator=torch.Generator(device=dev).manual_seed(15), backend="torch")
        assert k.backend == "cuda" and t.backend == "torch"
        assert torch.equal(k.inlier_count, t.inlier_count) and torch.equal(k.degenerate, t.degenerate)
        assert (k.center - t.center).norm(dim=-1).max() <= 1e-5
        assert (k.center.double().cpu() - CENTERS).norm(dim=-1).max() <= 0.005
