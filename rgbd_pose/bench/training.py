"""``training``: the pose net's training step throughput."""

from __future__ import annotations

from .timing import timeit


def bench_training(repeats: int = 200, batch: int = 8) -> dict[str, dict[str, float]]:
    """Training throughput of the pose net (lite): forward, loss (L_rank on, half the batch symmetric), backward, Adam.

    Random tensors of the real shapes, so this is the compute alone; the data
    pipeline's share shows in a real run's train_pose_log.csv (seconds per step).
    """
    import torch

    from model import build_pose_net, quaternion_to_matrix
    from model.offline.losses import LossWeights, batch_pose_loss

    steps = max(3, repeats // 40)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        g = torch.Generator().manual_seed(0)
        net = build_pose_net("lite", n_objects=8).to(device).train()
        c = net.cfg
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)
        q = torch.randn(batch, 4, generator=g)
        b = {
            "rgb": torch.randn(batch, 3, c.crop_size, c.crop_size, generator=g),
            "points": torch.randn(batch, c.n_points, 3, generator=g) * 0.03 + torch.tensor([0, 0, 0.6]),
            "choose": torch.randint(0, c.crop_size**2, (batch, c.n_points), generator=g),
            "obj_idx": torch.arange(batch) % 8,
            "R_gt": quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True)),
            "t_gt": torch.tensor([0, 0, 0.6]).expand(batch, 3).clone(),
            "model_points": torch.randn(batch, 200, 3, generator=g) * 0.03,
            "diameter": torch.full((batch,), 0.12),
            "symmetric": torch.arange(batch) % 2 == 0,
        }
        b = {k: v.to(device) for k, v in b.items()}
        weights = LossWeights(ranking=1.0)

        def step(b=b, net=net, opt=opt, device=device, weights=weights):
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device == "cuda"):
                o = net(b["rgb"], b["points"], b["choose"], b["obj_idx"])
            o = type(o)(*(x.float() for x in o))
            L = batch_pose_loss(o, net.anchors, b, weights)
            opt.zero_grad(set_to_none=True)
            L.total.backward()
            opt.step()
            if device == "cuda":
                torch.cuda.synchronize()

        r = timeit(step, steps, warmup=1)
        r["samples_per_s"] = batch / (r["p50_ms"] / 1e3)
        r["batch"] = batch
        out[f"{device}_posenet_lite_train_step_b{batch}"] = r
    return out
