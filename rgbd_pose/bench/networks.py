"""``networks``: forward latency of the pose net and the SegNet."""

from __future__ import annotations

from .timing import timeit


def bench_networks(repeats: int = 200) -> dict[str, dict[str, float]]:
    """Forward latency of the (untrained) networks: pose net per instance count, SegNet per frame."""
    import torch

    from model import build_pose_net, build_seg_net

    repeats = max(5, repeats // 20)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for config in ("lite", "paper"):
            if config == "paper" and device == "cpu" and repeats < 10:
                continue  # --quick: the paper net takes ~1 s per 5 instances on 2 cores
            net = build_pose_net(config, n_objects=8).to(device).eval()
            c = net.cfg
            for n in (1, 5, 10):
                rgb = torch.randn(n, 3, c.crop_size, c.crop_size, device=device)
                pts = torch.randn(n, c.n_points, 3, device=device) * 0.05 + torch.tensor([0, 0, 0.6], device=device)
                choose = torch.randint(0, c.crop_size**2, (n, c.n_points), device=device)
                obj = torch.zeros(n, dtype=torch.int64, device=device)

                def call(net=net, args=(rgb, pts, choose, obj), device=device):
                    with torch.no_grad():
                        net(*args)
                    if device == "cuda":
                        torch.cuda.synchronize()

                r = timeit(call, repeats, warmup=2)
                r["params_M"] = sum(p.numel() for p in net.parameters()) / 1e6
                out[f"{device}_posenet_{config}_{n}_instances"] = r
        seg = build_seg_net("lite", n_classes=9).to(device).eval()
        frame = torch.randn(1, 3, 480, 640, device=device)

        def seg_call(seg=seg, frame=frame, device=device):
            with torch.no_grad():
                seg(frame)
            if device == "cuda":
                torch.cuda.synchronize()

        r = timeit(seg_call, repeats, warmup=2)
        r["params_M"] = sum(p.numel() for p in seg.parameters()) / 1e6
        out[f"{device}_segnet_lite_640x480"] = r
    return out
