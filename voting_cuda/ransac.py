"""3D RANSAC voting for the object centre from per-point unit vectors.

Semantics (docs/geometry.md), shared by the torch path and the CUDA kernel:

1. Valid points: ``mask`` and finite point and direction with a non-zero
   direction; directions are normalised. Coordinates are centred on each
   instance's valid-point mean and computed in float64.
2. All ``max_rounds * hyps_per_round`` point pairs are drawn up front from
   ``generator``: fresh, independent pairs for every round (the reference draws
   one set and reuses it every round). Pair (a, b) has a != b, both valid.
3. Hypothesis: the midpoint of the exact common perpendicular of the lines
   p_a + s v_a and p_b + u v_b, at any angle (the reference's closed form is
   exact only for perpendicular lines). Pairs with sin^2(angle) < 1e-6 are
   rejected.
4. Point k is an inlier of hypothesis h when (h - p_k) . v_k >= theta |h - p_k|,
   evaluated as ((h - p_k) . v_k) |(h - p_k) . v_k| >= theta^2 |h - p_k|^2 (no
   square root, no division; h == p_k counts, a measure-zero case).
5. Rounds are taken in order; after each, with r the best inlier ratio so far and
   n the hypotheses drawn so far, stop once 1 - (1 - r^2)^n >= confidence
   (confidence = 1 disables early stopping). The best hypothesis is the first
   one with the highest count among the rounds taken.
6. The centre is the least-squares point closest to the best hypothesis's
   inlier lines: sum(I - v v^T) c = sum(I - v v^T) p. A singular system, fewer
   than 2 valid points or no valid hypothesis sets ``degenerate``; the centre is
   then the best hypothesis, else the valid-point mean, else 0: finite, never
   NaN, and never to be published.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

PARALLEL_SIN2 = 1e-6  # reject pairs closer than ~0.057 degrees to parallel
SINGULAR_RATIO = 1e-6  # lambda_min / inliers below this: the inlier lines do not pin a point
_MAX_CHUNK_ELEMENTS = 1 << 22  # hypotheses x points evaluated at once by the torch path


class VoteResult(NamedTuple):
    """Per instance: centre B x 3 (input dtype), counts and flags B, backend name."""

    center: torch.Tensor
    inlier_count: torch.Tensor  # int64, inliers of the returned centre
    inlier_ratio: torch.Tensor  # inlier_count / valid points (0 when there are none)
    n_hypotheses: torch.Tensor  # int64, hypotheses drawn before stopping
    degenerate: torch.Tensor  # bool
    backend: str  # "cuda" or "torch"


class Prepared(NamedTuple):
    """Checked, centred float64 inputs and the drawn pairs (shared by both backends)."""

    points: torch.Tensor  # B x N x 3, centred
    dirs: torch.Tensor  # B x N x 3, unit (0 where invalid)
    valid: torch.Tensor  # B x N bool
    n_valid: torch.Tensor  # B int64
    offset: torch.Tensor  # B x 3, the centring offset
    pairs: torch.Tensor  # B x (R*H) x 2 int64 point indices
    pair_ok: torch.Tensor  # B bool: instance has >= 2 valid points


def _check_inputs(points, directions, mask, hyps_per_round, max_rounds, inlier_threshold, confidence):
    if not isinstance(points, torch.Tensor) or not isinstance(directions, torch.Tensor):
        raise TypeError("ransac_vote: points and directions must be torch tensors")
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"ransac_vote: points must be B x N x 3, got shape {tuple(points.shape)}")
    if directions.shape != points.shape:
        raise ValueError(
            f"ransac_vote: directions shape {tuple(directions.shape)} != points shape {tuple(points.shape)}"
        )
    if directions.device != points.device:
        raise ValueError(f"ransac_vote: points on {points.device} but directions on {directions.device}")
    if mask is not None and (mask.shape != points.shape[:2] or mask.device != points.device):
        raise ValueError(
            f"ransac_vote: mask must be B x N = {tuple(points.shape[:2])} on {points.device}, "
            f"got {tuple(mask.shape)} on {mask.device}"
        )
    if not points.is_floating_point():
        raise ValueError(f"ransac_vote: points must be floating point, got {points.dtype}")
    if int(hyps_per_round) < 1 or int(max_rounds) < 1:
        raise ValueError(f"ransac_vote: hyps_per_round={hyps_per_round} and max_rounds={max_rounds} must be >= 1")
    if not 0.0 < float(inlier_threshold) < 1.0:
        raise ValueError(f"ransac_vote: inlier_threshold={inlier_threshold} must be in (0, 1) (a cosine)")
    if not 0.0 < float(confidence) <= 1.0:
        raise ValueError(f"ransac_vote: confidence={confidence} must be in (0, 1]")


def prepare(points, directions, mask, n_pairs: int, generator: torch.Generator | None) -> Prepared:
    """Validity, normalisation, centring and pair drawing: identical for both backends."""
    p = points.detach().to(torch.float64)
    v = directions.detach().to(torch.float64)
    norm = torch.linalg.vector_norm(v, dim=-1)
    valid = torch.isfinite(p).all(-1) & torch.isfinite(v).all(-1) & (norm > 1e-12)
    if mask is not None:
        valid &= mask.to(torch.bool)
    v = torch.where(valid[..., None], v / norm.clamp_min(1e-12)[..., None], torch.zeros_like(v))
    p = torch.where(valid[..., None], p, torch.zeros_like(p))
    n_valid = valid.sum(-1)
    offset = p.sum(1) / n_valid.clamp_min(1)[:, None]
    p = torch.where(valid[..., None], p - offset[:, None], torch.zeros_like(p))

    B = p.shape[0]
    gen_device = generator.device if generator is not None else p.device
    u = torch.rand((2, B, n_pairs), generator=generator, device=gen_device, dtype=torch.float64).to(p.device)
    n = n_valid.to(torch.float64)[:, None]
    first = torch.minimum((u[0] * n).long(), (n_valid - 1).clamp_min(0)[:, None])
    second = torch.minimum((u[1] * (n - 1)).long(), (n_valid - 2).clamp_min(0)[:, None])
    second = second + (second >= first).long()  # uniform over the valid points other than `first`
    # Valid indices first, in their original order: rank r -> point index.
    order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices
    pairs = torch.stack([order.gather(1, first), order.gather(1, second.clamp_max(p.shape[1] - 1))], dim=-1)
    return Prepared(p, v, valid, n_valid, offset, pairs, n_valid >= 2)


def hypotheses(prep: Prepared, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """B x K x 2 pairs -> (B x K x 3 hypotheses, B x K bool usable)."""
    idx = pairs.reshape(pairs.shape[0], -1)
    pa = prep.points.gather(1, idx[..., None].expand(-1, -1, 3)).reshape((*pairs.shape[:-1], 2, 3))
    va = prep.dirs.gather(1, idx[..., None].expand(-1, -1, 3)).reshape((*pairs.shape[:-1], 2, 3))
    p1, p2, v1, v2 = pa[..., 0, :], pa[..., 1, :], va[..., 0, :], va[..., 1, :]
    w0 = p1 - p2
    b = (v1 * v2).sum(-1)
    d = (v1 * w0).sum(-1)
    e = (v2 * w0).sum(-1)
    denom = 1.0 - b * b  # unit directions: a = c = 1; equals sin^2 of the angle
    ok = (denom >= PARALLEL_SIN2) & prep.pair_ok[:, None]
    safe = torch.where(ok, denom, torch.ones_like(denom))
    s = (b * e - d) / safe
    t = (e - b * d) / safe
    h = 0.5 * ((p1 + s[..., None] * v1) + (p2 + t[..., None] * v2))
    ok &= torch.isfinite(h).all(-1)
    return torch.where(ok[..., None], h, torch.zeros_like(h)), ok


def vote_operands(prep: Prepared, cos_threshold: float) -> torch.Tensor:
    """B x 5 x 2N per-point factors that turn the inlier test into one matrix product.

    With d = h - p and lhs = [h, 1, |h|^2] (B x K x 5), the first N columns of
    lhs @ operands are d.v = [h, 1, |h|^2] . [v, -p.v, 0] and the last N are
    -theta^2 |d|^2 = [h, 1, |h|^2] . [2 theta^2 p, -theta^2 |p|^2, -theta^2].
    Invalid points get a huge negative constant there, so they never count.
    """
    p, v = prep.points, prep.dirs
    th2 = cos_threshold * cos_threshold
    pv = (p * v).sum(-1, keepdim=True)
    pp = (p * p).sum(-1, keepdim=True)
    dot_rhs = torch.cat([v, -pv, torch.zeros_like(pv)], -1)  # B x N x 5
    const = torch.where(prep.valid[..., None], -th2 * pp, torch.full_like(pp, -1e30))
    nn_rhs = torch.cat([2.0 * th2 * p, const, torch.full_like(pp, -th2)], -1)  # -theta^2 |h - p|^2
    return torch.cat([dot_rhs, nn_rhs], 1).transpose(1, 2).contiguous()


def _vote_lhs(hyps: torch.Tensor) -> torch.Tensor:
    """B x K x 3 hypotheses -> B x K x 5 rows [h, 1, |h|^2] for :func:`vote_operands`."""
    return torch.cat([hyps, torch.ones_like(hyps[..., :1]), (hyps * hyps).sum(-1, keepdim=True)], -1)


def _count_chunk(lhs: torch.Tensor, operands: torch.Tensor) -> torch.Tensor:
    N = operands.shape[-1] // 2
    both = torch.bmm(lhs, operands)
    dot, q = both[..., :N], both[..., N:]
    q.addcmul_(dot, dot.abs())  # (d.v)|d.v| - theta^2 |d|^2
    return (q >= 0).sum(-1)


def count_inliers(
    prep: Prepared, hyps: torch.Tensor, ok: torch.Tensor, cos_threshold: float, operands: torch.Tensor | None = None
) -> torch.Tensor:
    """B x K x 3 hypotheses -> B x K int64 inlier counts (-1 for unusable hypotheses).

    Inlier: (d.v)|d.v| >= theta^2 |d|^2 with d = h - p, i.e. d.v / |d| >= theta.
    """
    operands = vote_operands(prep, cos_threshold) if operands is None else operands
    out = _count_chunked(_vote_lhs(hyps), operands)
    return torch.where(ok, out, torch.full_like(out, -1))


def _count_chunked(lhs: torch.Tensor, operands: torch.Tensor) -> torch.Tensor:
    """Counts for B x K hypothesis rows, at most _MAX_CHUNK_ELEMENTS products at a time."""
    B, K, _ = lhs.shape
    out = torch.empty((B, K), dtype=torch.int64, device=lhs.device)
    chunk = max(1, _MAX_CHUNK_ELEMENTS // max(1, operands.shape[-1] * B))
    for k0 in range(0, K, chunk):
        out[:, k0 : k0 + chunk] = _count_chunk(lhs[:, k0 : k0 + chunk], operands)
    return out


def _reached(best_count: torch.Tensor, n_valid: torch.Tensor, drawn, confidence: float) -> torch.Tensor:
    """Early-stop test 1 - (1 - r^2)^n >= confidence, r = best inlier ratio, n = hypotheses drawn."""
    ratio = best_count.clamp_min(0).to(torch.float64) / n_valid.clamp_min(1).to(torch.float64)
    return 1.0 - torch.pow(1.0 - ratio * ratio, drawn) >= confidence


def stop_round(round_best: torch.Tensor, n_valid: torch.Tensor, hyps_per_round: int, confidence: float) -> torch.Tensor:
    """B x R best count per round -> B int64: index of the last round taken (early stop)."""
    B, R = round_best.shape
    if confidence >= 1.0:
        return torch.full((B,), R - 1, dtype=torch.int64, device=round_best.device)
    drawn = torch.arange(1, R + 1, device=round_best.device, dtype=torch.float64) * hyps_per_round
    reached = _reached(torch.cummax(round_best, dim=1).values, n_valid[:, None], drawn[None, :], confidence)
    reached[:, -1] = True
    return reached.to(torch.int8).argmax(dim=1)


def select_best(counts: torch.Tensor, hyps_per_round: int, prep: Prepared, confidence: float):
    """B x (R*H) counts -> (best flat index B, best count B, rounds taken B)."""
    B = counts.shape[0]
    rounds = counts.reshape(B, -1, hyps_per_round)
    last = stop_round(rounds.max(-1).values, prep.n_valid, hyps_per_round, confidence)
    taken = torch.arange(rounds.shape[1], device=counts.device)[None, :] <= last[:, None]
    limited = torch.where(taken[..., None], rounds, torch.full_like(rounds, -1)).reshape(B, -1)
    best_count, best = limited.max(dim=1)  # first maximal index
    return best, best_count, last + 1


def _torch_counts_sequential(prep: Prepared, H: int, R: int, theta: float, confidence: float) -> torch.Tensor:
    """Round by round, skipping instances that have stopped; same result as evaluating every round."""
    B = prep.points.shape[0]
    counts = torch.full((B, R * H), -1, dtype=torch.int64, device=prep.points.device)
    operands = vote_operands(prep, theta)
    hyps, ok = hypotheses(prep, prep.pairs)  # cheap next to voting: all rounds at once
    lhs = _vote_lhs(hyps)
    active = torch.ones(B, dtype=torch.bool, device=counts.device)
    best = torch.full((B,), -1, dtype=torch.int64, device=counts.device)
    for r in range(R):
        sl = slice(r * H, (r + 1) * H)
        idx = active.nonzero()[:, 0] if r else None
        if idx is None or len(idx) == B:
            counts[:, sl] = torch.where(ok[:, sl], _count_chunked(lhs[:, sl], operands), -1)
        else:
            counts[idx, sl] = torch.where(ok[idx, sl], _count_chunked(lhs[idx, sl], operands[idx]), -1)
        if confidence < 1.0 and r + 1 < R:
            best = torch.maximum(best, counts[:, sl].max(1).values)
            active &= ~_reached(best, prep.n_valid, float((r + 1) * H), confidence)
            if not bool(active.any()):
                break
    return counts


def _torch_counts_all(prep: Prepared, H: int, R: int, theta: float) -> torch.Tensor:
    hyps, ok = hypotheses(prep, prep.pairs)
    return count_inliers(prep, hyps, ok, theta)


def finish(prep: Prepared, counts: torch.Tensor, H: int, theta: float, confidence: float, dtype, backend: str):
    """Best hypothesis -> least-squares centre, recount, flags. Shared by both backends."""
    B = counts.shape[0]
    best, best_count, rounds = select_best(counts, H, prep, confidence)
    has_hyp = best_count >= 0
    best_pairs = prep.pairs.gather(1, best[:, None, None].expand(-1, 1, 2))
    h_best, _ = hypotheses(prep, best_pairs)
    h_best = h_best[:, 0]

    inl = _inlier_mask(prep, h_best, theta) & has_hyp[:, None]
    w = inl.to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64, device=w.device)
    proj = eye - prep.dirs[..., :, None] * prep.dirs[..., None, :]  # B x N x 3 x 3
    A = (w[..., None, None] * proj).sum(1)
    rhs = (w[..., None, None] * proj @ prep.points[..., None]).sum(1)[..., 0]
    n_inl = w.sum(1)
    lam_min = torch.linalg.eigvalsh(A)[:, 0]
    solvable = has_hyp & (n_inl >= 2) & (lam_min > SINGULAR_RATIO * n_inl.clamp_min(1))
    A_safe = torch.where(solvable[:, None, None], A, eye.expand(B, 3, 3))
    c_ls = torch.linalg.solve(A_safe, torch.where(solvable[:, None], rhs, torch.zeros_like(rhs)))
    center = torch.where(solvable[:, None], c_ls, torch.where(has_hyp[:, None], h_best, torch.zeros_like(h_best)))
    center = torch.where(torch.isfinite(center).all(-1, keepdim=True), center, torch.zeros_like(center))

    final_count = torch.where(solvable, _inlier_mask(prep, center, theta).sum(1), best_count.clamp_min(0))
    ratio = final_count.to(torch.float64) / prep.n_valid.clamp_min(1).to(torch.float64)
    degenerate = ~solvable
    return VoteResult(
        center=(center + prep.offset).to(dtype),
        inlier_count=final_count,
        inlier_ratio=ratio.to(dtype),
        n_hypotheses=torch.where(prep.pair_ok, rounds * H, torch.zeros_like(rounds)),
        degenerate=degenerate,
        backend=backend,
    )


def _inlier_mask(prep: Prepared, centers: torch.Tensor, theta: float) -> torch.Tensor:
    """B x 3 centres -> B x N inlier mask, by the same rule as :func:`count_inliers`."""
    d = centers[:, None, :] - prep.points
    dot = (d * prep.dirs).sum(-1)
    return (dot * dot.abs() >= theta * theta * (d * d).sum(-1)) & prep.valid


def ransac_vote(
    points: torch.Tensor,
    directions: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    hyps_per_round: int = 128,
    max_rounds: int = 20,
    inlier_threshold: float = 0.99,
    confidence: float = 0.99,
    generator: torch.Generator | None = None,
    backend: str = "auto",
) -> VoteResult:
    """Vote the 3D centre of each of B instances from per-point unit vectors.

    Args:
        points: B x N x 3 points [m], camera frame.
        directions: B x N x 3 vectors from each point towards the centre (normalised here).
        mask: B x N bool validity (padding, missing depth); None = all valid.
        hyps_per_round, max_rounds: hypotheses per round and the round limit.
        inlier_threshold: cosine theta of the inlier test.
        confidence: early-stop confidence; 1.0 runs every round.
        generator: torch.Generator for the pair draws; results are deterministic under it.
        backend: "auto" (the CUDA kernel for CUDA tensors when it builds, else torch),
            "torch" or "cuda" (raises if the kernel is unavailable).

    Returns:
        VoteResult; see the module docstring for the exact semantics.
    """
    _check_inputs(points, directions, mask, hyps_per_round, max_rounds, inlier_threshold, confidence)
    if backend not in ("auto", "torch", "cuda"):
        raise ValueError(f"ransac_vote: backend must be 'auto', 'torch' or 'cuda', got {backend!r}")
    H, R, theta, conf = int(hyps_per_round), int(max_rounds), float(inlier_threshold), float(confidence)
    use_cuda = False
    if points.is_cuda and backend in ("auto", "cuda"):
        from . import cuda_backend

        use_cuda = cuda_backend.available()
        if backend == "cuda" and not use_cuda:
            raise RuntimeError(f"ransac_vote: CUDA kernel unavailable: {cuda_backend.unavailable_reason()}")
    elif backend == "cuda":
        raise ValueError(f"ransac_vote: backend='cuda' needs CUDA tensors, got {points.device}")

    if points.shape[0] == 0 or points.shape[1] == 0:  # no instances, or nothing to vote with
        B, dev = points.shape[0], points.device
        zeros = torch.zeros(B, dtype=torch.int64, device=dev)
        return VoteResult(
            torch.zeros((B, 3), dtype=points.dtype, device=dev),
            zeros,
            torch.zeros(B, dtype=points.dtype, device=dev),
            zeros.clone(),
            torch.ones(B, dtype=torch.bool, device=dev),
            "torch",
        )
    with torch.no_grad():
        prep = prepare(points, directions, mask, R * H, generator)
        if use_cuda:
            from . import cuda_backend

            counts = cuda_backend.count_hypotheses(prep, theta)
        elif points.is_cuda:
            counts = _torch_counts_all(prep, H, R, theta)  # no per-round host sync on GPU
        else:
            counts = _torch_counts_sequential(prep, H, R, theta, conf)
        return finish(prep, counts, H, theta, conf, points.dtype, "cuda" if use_cuda else "torch")
