"""The benchmarks' inputs: camera messages, the benchmark frame, noisy copies and tracking sequences
(rendered once, then cached under ``cache_dir()``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..resources import cache_dir


def synthetic_rgbd_messages(width: int = 640, height: int = 480, seed: int = 0):
    """A random 640x480 rgb8 + 16UC1 + CameraInfo triple, as a camera driver sends them."""
    from std_msgs.msg import Header

    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    rng = np.random.default_rng(seed)
    header = Header(frame_id="camera_color_optical_frame")
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth_mm = rng.integers(0, 3000, (height, width), dtype=np.uint16)
    K = np.array([[615.0, 0.0, width / 2], [0.0, 615.0, height / 2], [0.0, 0.0, 1.0]])
    info = intrinsics_to_camera_info(K, width, height, header)
    return numpy_to_image(rgb, "rgb8", header), numpy_to_image(depth_mm, "16UC1", header), info


def bench_frame():
    """The benchmark frame: 640x480, the 8 demo objects, no distractors (generated once, then cached)."""
    from model.offline.bop import BopDataset

    from ..stream import make_stream_data

    data = make_stream_data(
        cache_dir() / "bench_stream_8obj", frames=2, objects_per_frame=(8, 8), seed=908, distractors=(0, 0)
    )
    ds = BopDataset(data, "train")
    scene_id, im_id = ds.frames()[0]
    masks = [(g.obj_id, ds.mask(scene_id, im_id, k, visible=True)) for k, g in enumerate(ds.gt(scene_id, im_id))]
    return ds.frame(scene_id, im_id), masks


def bench_frame_messages(
    f, width: int | None = None, height: int | None = None, stamp_ns: int = 0, keep_focal: bool = False
):
    """(rgb8, 16UC1, CameraInfo) messages of a frame as a camera driver sends them, optionally resized to
    width x height (colour linear, depth nearest, K scaled with it; ``keep_focal``: the focal length kept,
    a much wider lens)."""
    import cv2
    from std_msgs.msg import Header

    from model.inference.crops import scale_intrinsics
    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    H, W = f.depth_m.shape
    w, h = width or W, height or H
    rgb, depth, K = f.rgb, f.depth_m, np.asarray(f.K, dtype=np.float64)
    if (w, h) != (W, H):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        K = scale_intrinsics(K, w / W, h / H)
        if keep_focal:
            K[0, 0], K[1, 1] = f.K[0, 0], f.K[1, 1]
    hdr = Header(frame_id="camera_color_optical_frame")
    hdr.stamp.sec, hdr.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return (
        numpy_to_image(rgb, "rgb8", hdr),
        numpy_to_image(np.round(depth * 1000).astype(np.uint16), "16UC1", hdr),
        intrinsics_to_camera_info(K, w, h, hdr),
    )


def noisy_frame(f, rng: np.random.Generator, depth_sd_m: float = 0.001, rgb_sd: float = 3.0):
    """The frame with fresh sensor noise: Gaussian on the valid depth [m] and on the colour."""
    from types import SimpleNamespace

    depth = np.where(f.depth_m > 0, f.depth_m + rng.normal(0, depth_sd_m, f.depth_m.shape), 0).astype(np.float32)
    rgb = np.clip(f.rgb + rng.normal(0, rgb_sd, f.rgb.shape), 0, 255).astype(np.uint8)
    return SimpleNamespace(rgb=rgb, depth_m=depth, K=f.K)


def tracking_sequence(trajectory: str, frames: int, seed: int = 960, depth_model: str = "gaussian") -> list:
    """A 30 Hz sequence of one scene of 5 demo objects along a camera ``trajectory`` (model/offline/sensor.py),
    with the sensor noise of ``depth_model``, as [(frame, ground truth)] (rendered once, then cached)."""
    from model.offline.bop import BopDataset

    ds = BopDataset(tracking_sequence_dir(trajectory, frames, seed, depth_model), "train")
    return [(ds.frame(s, i), ds.gt(s, i)) for s, i in ds.frames()]


def tracking_sequence_dir(trajectory: str, frames: int, seed: int = 960, depth_model: str = "gaussian") -> Path:
    """The dataset directory (split ``train``, one scene) of ``tracking_sequence``, rendered on first use."""
    from dataclasses import replace as _replace

    from model.offline.synth import SynthConfig, generate

    from ..resources import config_file

    name = f"bench_sequence_{trajectory}_{frames}"
    if (seed, depth_model) != (960, "gaussian"):
        name += f"_{seed}_{depth_model}"
    out = cache_dir() / name
    if not (out / "synth_stats_train.json").exists():
        cfg = _replace(
            SynthConfig(),
            objects_per_scene=(5, 5),
            distractors=(0, 0),
            trajectory=trajectory,
            depth_model=depth_model,
            elevation_deg=(40.0, 60.0),
        )
        generate(config_file("objects/demo.yaml"), out, 1, frames, seed=seed, workers=1, cfg=cfg, progress=False)
    return out


# the full-table views (objects of the demo set, more instances of some of them, distractors): the first seed
# from the base whose view shows every instance at least TABLE_MIN_VISIB visible (BOP visib_fract)
TABLE_VIEWS = {8: dict(objects=(8, 8), extra=(0, 0), seed=1800), 12: dict(objects=(8, 8), extra=(4, 4), seed=1900)}
# more views of the 8 demo objects, each with its own layout and sensor: held out of every choice of the tracker
# (the views at seeds 2400-2900 were the tuning ones of the ICP's normal gate and the unpublished retries)
HELD_OUT_TABLE_VIEWS = ((3100, "structured_light"), (3200, "gaussian"), (3300, "tof"), (3400, "structured_light"))
TABLE_MIN_VISIB = 0.5
TABLE_FRAMES = 30  # a static camera: the same view, each image with its own sensor noise


def table_view(n_instances: int, tries: int = 40):
    """A static view of a full table: ``n_instances`` (8 or 12, TABLE_VIEWS) instances, every one at least half
    visible, with two distractors, seen TABLE_FRAMES times by a camera that does not move, each image with its
    own sensor noise; as (dataset directory (split ``train``), [(frame, ground truth)]) (rendered once, then
    cached)."""
    view = TABLE_VIEWS[n_instances]
    return table_view_at(view["objects"], view["extra"], view["seed"], "structured_light", tries)


def table_view_at(objects: tuple, extra: tuple, seed: int, depth_model: str, tries: int = 40):
    """table_view's static full table, from any ``seed`` on (the first whose every instance is at least
    TABLE_MIN_VISIB visible), with ``objects`` and ``extra`` instances (SynthConfig's objects_per_scene and
    extra_instances ranges) and ``depth_model``'s sensor noise (model/offline/sensor.py; structured_light: a
    consumer RGB-D camera's noise, quantisation and shadows)."""
    from dataclasses import replace as _replace

    from model.offline.bop import BopDataset
    from model.offline.scoring import visib_fractions
    from model.offline.synth import SynthConfig, generate

    from ..resources import config_file

    cfg = _replace(
        SynthConfig(),
        objects_per_scene=tuple(objects),
        extra_instances=tuple(extra),
        distractors=(2, 2),
        drop_area=0.3,
        elevation_deg=(55.0, 75.0),
        distance=(0.6, 0.8),
        trajectory="orbit",
        orbit_deg_s=0.0,
        depth_model=depth_model,
    )
    n_instances = objects[0] + extra[0]
    suffix = "" if depth_model == "structured_light" else f"_{depth_model}"
    for s in range(seed, seed + tries):
        out = cache_dir() / f"bench_table_{n_instances}_{s}_static{TABLE_FRAMES}{suffix}"
        if not (out / "synth_stats_train.json").exists():
            generate(config_file("objects/demo.yaml"), out, 1, TABLE_FRAMES, seed=s, workers=1, cfg=cfg, progress=False)
        ds = BopDataset(out, "train")
        frames = ds.frames()
        gts, visib = ds.gt(*frames[0]), visib_fractions(ds, *frames[0])
        if len(gts) == n_instances and min(visib) >= TABLE_MIN_VISIB:
            return out, [(ds.frame(*k), ds.gt(*k)) for k in frames]
    raise RuntimeError(f"no {n_instances}-instance table view with every instance {TABLE_MIN_VISIB:.0%} visible")
