"""``voting``: the RANSAC centre vote, torch and CUDA."""

from __future__ import annotations

from .timing import summary, timeit


def _voting_inputs(B: int, N: int, outliers: float, device, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(B, 1, 3, generator=g) * torch.tensor([0.4, 0.3, 0.6]) + torch.tensor([-0.2, -0.15, 0.5])
    offsets = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g), dim=-1) * 0.05
    dirs = -offsets / offsets.norm(dim=-1, keepdim=True)
    bad = torch.rand(B, N, generator=g) < outliers
    dirs[bad] = torch.nn.functional.normalize(torch.randn(int(bad.sum()), 3, generator=g), dim=-1)
    return (centres + offsets).to(device), dirs.to(device)


def bench_voting(repeats: int = 200) -> dict[str, dict[str, float]]:
    """ransac_vote: the full 20 x 128 budget (confidence=1) and a typical early-stopping frame."""
    import torch

    from voting_cuda import cuda_backend, ransac_vote

    repeats = max(10, repeats // 10)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        backends = ["torch"] + (["cuda"] if device == "cuda" and cuda_backend.available() else [])
        for backend in backends:
            for B, conf, outl, label in [
                (1, 1.0, 0.5, "B1_N1000_2560hyps"),
                (10, 1.0, 0.5, "B10_N1000_2560hyps"),
                (10, 0.99, 0.5, "B10_N1000_early_stop"),
            ]:
                pts, dirs = _voting_inputs(B, 1000, outl, device)

                def call(pts=pts, dirs=dirs, conf=conf, backend=backend, device=device):
                    ransac_vote(pts, dirs, confidence=conf, backend=backend)
                    if device == "cuda":
                        torch.cuda.synchronize()

                out[f"{device}_{backend}_{label}"] = timeit(call, repeats, warmup=3)
    if torch.cuda.is_available():
        out.update(_bench_vote_counting_gpu(repeats))
    return out


def _bench_vote_counting_gpu(repeats: int) -> dict[str, dict[str, float]]:
    """The counting stage alone (hypotheses + votes for 10 x 2560 hypotheses), CUDA events."""
    import torch

    from voting_cuda import cuda_backend
    from voting_cuda.ransac import count_inliers, hypotheses, prepare

    pts, dirs = _voting_inputs(10, 1000, 0.5, "cuda")
    prep = prepare(pts, dirs, None, 2560, None)
    fns = {"torch": lambda: count_inliers(prep, *hypotheses(prep, prep.pairs), 0.99)}
    if cuda_backend.available():
        fns["cuda"] = lambda: cuda_backend.count_hypotheses(prep, 0.99)
    out = {}
    for name, fn in fns.items():
        for _ in range(5):
            fn()
        samples = []
        for _ in range(repeats):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            samples.append(start.elapsed_time(end))
        out[f"cuda_{name}_counting_only_B10_N1000_2560hyps"] = summary(samples)
    return out
