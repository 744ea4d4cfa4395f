"""Training loops for the pose and segmentation networks (``rgbd-pose train-pose`` / ``train-seg``).

Both write a checkpoint after every epoch (model/inference/checkpoint.py, safe to load),
a CSV log of every step and a JSON summary, resume from their own checkpoint,
use bf16 autocast on CUDA, and run multi-GPU under ``torchrun`` (DDP; rank 0
logs and saves). The paper's learning-rate schedule is an option: x0.6 once the
validation mean ADD(-S) is below 0.016 m, x0.5 once it is below 0.013 m.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
import yaml
from torch.nn import functional as F

from ..inference.checkpoint import (
    load_pose_checkpoint,
    load_seg_checkpoint,
    object_meta,
    save_pose_checkpoint,
    save_seg_checkpoint,
)
from ..inference.objects import load_object_set
from ..inference.posenet import build_pose_net
from ..inference.segnet import SegNetConfig, build_seg_net, seg_input
from .dataset import Augment, PoseSamples, color_jitter
from .losses import LossWeights, batch_pose_loss


@dataclass(frozen=True)
class TrainPoseConfig:
    net: str = "lite"
    n_anchors: int = 60
    rotation: str = "anchors"  # "regression": the ablation baseline
    shared_global: bool = False
    regulariser_weight: float = 2.0  # 0: the "without L_reg" ablation
    ranking_weight: float = 0.0  # L_rank (model/offline/losses.py), beyond the paper; 0 = the paper's loss
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-4
    lr_schedule: str = "none"  # "paper": decay on validation ADD(-S), method.md
    n_model_points: int = 500
    augment: bool = True
    mask_noise: float = 0.0  # probability of a segmenter-like mask error per sample (model/offline/dataset.py Augment)
    min_visib_fract: float = 0.2
    val_fraction: float = 0.1  # held-out instances for validation (by scene) when no val split is given
    workers: int = 0
    seed: int = 0
    amp: bool = True  # bf16 autocast, CUDA only
    max_steps_per_epoch: int = 0  # 0 = the whole dataset
    # fine-tuning phase, as TrainSegConfig's: from epoch lr_drop_epoch on (0-based; 0 = never) the rate is the
    # schedule's rate x lr_drop_factor, set per epoch so a resumed run enters it
    lr_drop_epoch: int = 0
    lr_drop_factor: float = 0.1


@dataclass(frozen=True)
class TrainSegConfig:
    net: str = "lite"
    epochs: int = 20
    batch_size: int = 4
    lr: float = 1e-3
    # step schedule: from epoch lr_drop_epoch on (counted from 0; 0 = never) the rate is lr x lr_drop_factor;
    # set per epoch from the config, so a resumed run can enter its fine-tuning phase
    lr_drop_epoch: int = 0
    lr_drop_factor: float = 0.1
    background_weight: float = 0.3  # background outnumbers objects ~50:1
    depth_input: str = "none"  # "normals": the SegNet also sees the depth's surface normals (model/inference/segnet.py)
    normal_window: int = 0  # those normals from the depth smoothed over +-w pixels (SegNetConfig.normal_window)
    # > 0: every frame is scaled so that its focal length is this many pixels (SegNetConfig.input_focal),
    # times exp(U(-j, j)) with j = focal_jitter (apparent distance), and trained on random crop_size crops
    input_focal: float = 0.0
    focal_jitter: float = 0.2
    crop_size: tuple[int, int] = (320, 240)  # width, height
    augment: bool = True
    workers: int = 0
    seed: int = 0
    amp: bool = True
    max_steps_per_epoch: int = 0


def load_config(cls, path: str | Path | None, overrides: dict):
    """A config dataclass from a YAML file (keys = field names) plus non-None overrides."""
    values = {}
    if path is not None:
        data = yaml.safe_load(Path(path).read_text()) or {}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown {cls.__name__} key(s) {unknown}; known: {sorted(known)}")
        values.update(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return replace(cls(), **values)


def _device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _dist():
    """(rank, world size), initialising torch.distributed under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    rank = torch.distributed.get_rank() if world > 1 else 0
    return rank, world


def _autocast(device: torch.device, amp: bool):
    if device.type == "cuda" and amp:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)


def _split_by_scene(items, fraction: float, seed: int):
    scenes = sorted({s for s, _, _ in items})
    if fraction <= 0 or len(scenes) < 2:
        return list(range(len(items))), []
    rng = np.random.default_rng(seed)
    n_val = max(1, round(len(scenes) * fraction))
    val_scenes = set(rng.choice(scenes, n_val, replace=False).tolist())
    train = [i for i, it in enumerate(items) if it[0] not in val_scenes]
    val = [i for i, it in enumerate(items) if it[0] in val_scenes]
    return train, val


@torch.no_grad()
def _init_weights(load_fn, ckpt: Path, dev, net, partial: bool = False) -> None:
    """Start from another checkpoint's weights (fine-tuning): same architecture, fresh optimizer and epoch 0.
    A SegNet may start from a narrower one (``widen_state``: lite -> mid). ``partial``: a network of the
    same architecture for another object set: every tensor whose name and shape match (the trunks; not the
    per-object heads) is copied, the rest keeps its fresh initialisation."""
    from ..inference.segnet import SegNet, widen_state

    loaded, _ = load_fn(ckpt, dev)
    try:
        state = loaded.state_dict()
        if isinstance(net, SegNet) and loaded.cfg.stages != net.cfg.stages:
            state = widen_state(state, net)
        if partial:
            own = net.state_dict()
            state = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
            if not state:
                raise ValueError("no tensor matches")
            net.load_state_dict(state, strict=False)
            return
        net.load_state_dict(state)
    except (RuntimeError, ValueError) as e:
        raise ValueError(f"--init {ckpt}: its network does not match this config's ({e})") from e


def _resume(load_fn, ckpt: Path, dev, net, opt) -> dict:
    """Weights and optimizer from our own checkpoint; returns the saved training state."""
    loaded, meta = load_fn(ckpt, dev)
    net.load_state_dict(loaded.state_dict())
    state = dict(meta["train"])
    opt.load_state_dict(state.pop("optimizer"))
    return state


def paper_lr_decay(lr: float, decays: int, val_add_s_m: float) -> tuple[float, int]:
    """The paper's schedule: x0.6 once validation mean ADD(-S) < 0.016 m, then x0.5 once < 0.013 m."""
    for threshold, factor in ((0.016, 0.6), (0.013, 0.5))[decays:]:
        if not val_add_s_m < threshold:
            break
        lr, decays = lr * factor, decays + 1
    return lr, decays


def validate_pose(net, dataset, indices, device, batch_size: int = 16) -> dict:
    """Mean ADD(-S) [m] and accuracy at 0.1 d with ground-truth masks (the pose stage alone)."""
    from voting_cuda import ransac_vote

    from .metrics import add_s_batch

    errors, diam = [], []
    for k in range(0, len(indices), batch_size):
        items = [dataset[i] for i in indices[k : k + batch_size]]
        b = {key: torch.stack([it[key] for it in items]).to(device) for key in items[0]}
        pred = net.predict(b["rgb"], b["points"], b["choose"], b["obj_idx"])
        vote = ransac_vote(b["points"], pred.directions, generator=torch.Generator(device=device).manual_seed(0))
        errors.append(add_s_batch(pred.R, vote.center, b["R_gt"], b["t_gt"], b["model_points"], b["symmetric"]).cpu())
        diam.append(b["diameter"].cpu())
    if not errors:
        return {"mean_add_s_m": float("nan"), "accuracy_0.1d": float("nan"), "n": 0}
    e, d = torch.cat(errors), torch.cat(diam)
    return {"mean_add_s_m": float(e.mean()), "accuracy_0.1d": float((e < 0.1 * d).float().mean()), "n": len(e)}


def _loader(ds, cfg, world: int):
    """(sampler, DataLoader) over ``ds``: shuffled from ``cfg.seed``, split across ``world`` processes (DDP)."""
    sampler = torch.utils.data.distributed.DistributedSampler(ds, seed=cfg.seed) if world > 1 else None
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=cfg.batch_size,
        shuffle=sampler is None,
        sampler=sampler,
        num_workers=cfg.workers,
        drop_last=len(ds) > cfg.batch_size,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    return sampler, loader


def train_pose(
    data: str | Path,
    objects_yaml: str | Path,
    out: str | Path,
    cfg: TrainPoseConfig,
    split: str = "train",
    val_split: str | None = None,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    init: str | Path | None = None,
    init_partial: bool = False,
) -> dict:
    """Train the pose network on a BOP dataset of ``objects_yaml``'s objects; returns the summary.

    ``init``: a checkpoint directory whose pose.pt weights start the run (fine-tuning); ignored
    when ``resume`` finds a checkpoint in ``out``. ``init_partial``: that checkpoint is of another
    object set, and only its matching tensors are taken (``_init_weights``).
    """
    from tqdm import tqdm

    rank, world = _dist()
    dev = _device(device)
    out = Path(out)
    torch.manual_seed(cfg.seed + rank)
    objects = load_object_set(objects_yaml)
    obj_ids = [o.obj_id for o in objects]
    net = build_pose_net(
        cfg.net, n_objects=len(objects), n_anchors=cfg.n_anchors, rotation=cfg.rotation, shared_global=cfg.shared_global
    ).to(dev)
    c = net.cfg
    aug = Augment(mask_noise=cfg.mask_noise) if cfg.augment else None
    declared = {o.obj_id: o.symmetric for o in objects}  # the object set wins over the data's models_info
    sample_args = dict(
        n_points=c.n_points,
        crop_size=c.crop_size,
        n_model_points=cfg.n_model_points,
        min_visib_fract=cfg.min_visib_fract,
        symmetric=declared,
    )
    train_ds = PoseSamples(data, split, obj_ids, augment=aug, seed=cfg.seed, **sample_args)
    names = [o.name for o in objects if o.obj_id in train_ds.symmetry_overrides and not o.add_s]
    if names and rank == 0:  # (an object scored with ADD-S by its metric has no symmetry in models_info)
        print(
            f"train-pose: {names}: symmetry as declared in {objects_yaml}, not as in {data}/models/models_info.json "
            "(the dataset was made from another object set)",
            file=sys.stderr,
        )
    if val_split:
        val_ds = PoseSamples(data, val_split, obj_ids, **sample_args)
        train_idx, val_idx = list(range(len(train_ds))), list(range(len(val_ds)))
    else:
        val_ds = PoseSamples(
            data,
            split,
            obj_ids,
            n_points=c.n_points,
            crop_size=c.crop_size,
            n_model_points=cfg.n_model_points,
            min_visib_fract=cfg.min_visib_fract,
            symmetric=declared,
        )
        train_idx, val_idx = _split_by_scene(train_ds.items, cfg.val_fraction, cfg.seed)
    if len(train_idx) < 2:
        raise ValueError(f"{data}/{split}: only {len(train_idx)} training instances of objects {obj_ids}")
    subset = torch.utils.data.Subset(train_ds, train_idx)
    sampler, loader = _loader(subset, cfg, world)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    state = {"epoch": 0, "step": 0, "lr": cfg.lr, "decays": 0, "history": []}
    ckpt = out / "pose.pt"
    if resume and ckpt.exists():
        state = _resume(load_pose_checkpoint, ckpt, dev, net, opt)
    elif init is not None:
        _init_weights(load_pose_checkpoint, Path(init) / "pose.pt", dev, net, init_partial)
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    weights = LossWeights(regulariser=cfg.regulariser_weight, ranking=cfg.ranking_weight)
    meta_objects = object_meta(objects)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_pose_log.csv"
    log = open(log_path, "a", newline="") if rank == 0 else None
    writer = csv.writer(log) if log else None
    if writer and log.tell() == 0:
        writer.writerow(
            ["epoch", "step", "total", "rotation", "regulariser", "translation", "ranking", "lr", "seconds"]
        )
    t0 = time.perf_counter()
    try:
        for epoch in range(state["epoch"], cfg.epochs):
            train_ds.set_epoch(epoch)
            if sampler is not None:
                sampler.set_epoch(epoch)
            lr = dropped_lr(state["lr"], cfg, epoch)  # state["lr"] stays the paper schedule's
            for g in opt.param_groups:
                g["lr"] = lr
            net.train()
            bar = tqdm(loader, desc=f"pose epoch {epoch + 1}/{cfg.epochs}", disable=not progress or rank != 0)
            for i, b in enumerate(bar):
                if cfg.max_steps_per_epoch and i >= cfg.max_steps_per_epoch:
                    break
                b = {k: v.to(dev, non_blocking=True) for k, v in b.items()}
                with _autocast(dev, cfg.amp):
                    o = model(b["rgb"], b["points"], b["choose"], b["obj_idx"])
                o = type(o)(*(x.float() for x in o))
                terms = batch_pose_loss(o, net.anchors, b, weights, regression=cfg.rotation == "regression")
                opt.zero_grad(set_to_none=True)
                terms.total.backward()
                opt.step()
                state["step"] += 1
                if writer:
                    writer.writerow(
                        [
                            epoch,
                            state["step"],
                            *(f"{float(x.detach()):.6f}" for x in terms[:5]),
                            lr,
                            f"{time.perf_counter() - t0:.1f}",
                        ]
                    )
                bar.set_postfix(loss=f"{float(terms.total.detach()):.3f}")
            val = validate_pose(net, val_ds, val_idx, dev) if val_idx else {}
            if cfg.lr_schedule == "paper" and val:
                state["lr"], state["decays"] = paper_lr_decay(state["lr"], state["decays"], val["mean_add_s_m"])
            state["epoch"] = epoch + 1
            state["history"].append({"epoch": epoch + 1, "seconds": time.perf_counter() - t0, **val})
            if rank == 0:
                save_pose_checkpoint(
                    ckpt, net, meta_objects, {**state, "optimizer": opt.state_dict(), "config": asdict(cfg)}
                )
                log.flush()
    finally:
        if log:
            log.close()
    summary = {
        "config": asdict(cfg),
        "objects": obj_ids,
        "train_instances": len(train_idx),
        "val_instances": len(val_idx),
        "device": str(dev),
        "world_size": world,
        "seconds": time.perf_counter() - t0,
        "history": state["history"],
    }
    if rank == 0:
        (out / "train_pose_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


class SegFrames(torch.utils.data.Dataset):
    """Whole frames with label images: 0 background, k + 1 for obj_ids[k] (visible masks)."""

    def __init__(
        self,
        data,
        split: str,
        obj_ids: list[int],
        augment: bool,
        seed: int = 0,
        depth_input: str = "none",
        normal_window: int = 0,
        input_focal: float = 0.0,
        focal_jitter: float = 0.0,
        crop_size: tuple[int, int] = (320, 240),
    ):
        """``input_focal`` > 0: frames come scaled to that focal length (x exp(U(-focal_jitter, focal_jitter))
        when augmenting) and cropped to ``crop_size`` (padding labelled -100, ignored by the loss), to be
        run at scale 1; otherwise whole frames, run at the network's input_scale."""
        from .bop import BopDataset

        self.ds = BopDataset(data, split)
        self.frames = self.ds.frames()
        self.class_of = {o: i + 1 for i, o in enumerate(obj_ids)}
        self.augment, self.seed, self.epoch = augment, seed, 0
        self.depth_input = depth_input
        self.input_cfg = SegNetConfig(depth_input=depth_input, normal_window=normal_window)
        self.input_focal, self.focal_jitter, self.crop_size = float(input_focal), float(focal_jitter), crop_size

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, idx):
        scene_id, im_id = self.frames[idx]
        f = self.ds.frame(scene_id, im_id)
        labels = np.zeros(f.depth_m.shape, np.int64)
        for k, g in enumerate(self.ds.gt(scene_id, im_id)):
            if g.obj_id in self.class_of:
                labels[self.ds.mask(scene_id, im_id, k, visible=True)] = self.class_of[g.obj_id]
        rgb = f.rgb
        flip = False
        rng = np.random.default_rng([self.seed, self.epoch, idx])
        if self.augment:
            rgb = color_jitter(rgb, (0.2, 0.2, 0.2, 0.05), rng)
            flip = rng.random() < 0.5
        x = seg_input(self.input_cfg, rgb, f.depth_m, f.K)
        if self.input_focal > 0:
            x, labels = self._scaled_crop(x, labels, f.K, rng)
        if flip:  # a mirrored image has mirrored normals: x component negated
            x, labels = x[:, :, ::-1].copy(), labels[:, ::-1]
            if self.depth_input == "normals":
                x[3] *= -1
        return torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(labels.copy())

    def _scaled_crop(self, x: np.ndarray, labels: np.ndarray, K: np.ndarray, rng: np.random.Generator):
        import cv2

        s = self.input_focal / float(K[0, 0])
        if self.augment and self.focal_jitter > 0:
            s *= float(np.exp(rng.uniform(-self.focal_jitter, self.focal_jitter)))
        H, W = labels.shape
        w, h = max(1, round(W * s)), max(1, round(H * s))
        xs = cv2.resize(np.ascontiguousarray(x.transpose(1, 2, 0)), (w, h), interpolation=cv2.INTER_LINEAR)
        xs = xs.reshape(h, w, -1).transpose(2, 0, 1)
        ls = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST).astype(np.int64)
        cw, ch = self.crop_size
        out_x = np.zeros((x.shape[0], ch, cw), np.float32)
        out_l = np.full((ch, cw), -100, np.int64)  # padding: ignored by the loss
        x0 = int(rng.integers(0, w - cw + 1)) if w > cw else 0
        y0 = int(rng.integers(0, h - ch + 1)) if h > ch else 0
        cx, cy = min(cw, w), min(ch, h)
        out_x[:, :cy, :cx] = xs[:, y0 : y0 + cy, x0 : x0 + cx]
        out_l[:cy, :cx] = ls[y0 : y0 + cy, x0 : x0 + cx]
        return out_x, out_l


def dropped_lr(lr: float, cfg: TrainSegConfig | TrainPoseConfig, epoch: int) -> float:
    """``lr`` in ``epoch`` (0-based), x cfg.lr_drop_factor from cfg.lr_drop_epoch on (0 = never)."""
    if cfg.lr_drop_epoch > 0 and epoch >= cfg.lr_drop_epoch:
        return lr * cfg.lr_drop_factor
    return lr


def seg_lr(cfg: TrainSegConfig, epoch: int) -> float:
    """The SegNet's learning rate in ``epoch`` (0-based): cfg.lr, x lr_drop_factor from lr_drop_epoch on."""
    return dropped_lr(cfg.lr, cfg, epoch)


def train_seg(
    data,
    objects_yaml,
    out,
    cfg: TrainSegConfig,
    split: str = "train",
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    init: str | Path | None = None,
    init_partial: bool = False,
) -> dict:
    """Train the SegNet; ``init`` and ``init_partial`` as train_pose's (seg.pt of that directory)."""
    from tqdm import tqdm

    rank, world = _dist()
    dev = _device(device)
    out = Path(out)
    torch.manual_seed(cfg.seed + rank)
    obj_ids = [o.obj_id for o in load_object_set(objects_yaml)]
    net = build_seg_net(
        cfg.net,
        n_classes=len(obj_ids) + 1,
        depth_input=cfg.depth_input,
        normal_window=cfg.normal_window,
        input_focal=cfg.input_focal,
    ).to(dev)
    ds = SegFrames(
        data,
        split,
        obj_ids,
        cfg.augment,
        cfg.seed,
        cfg.depth_input,
        cfg.normal_window,
        cfg.input_focal,
        cfg.focal_jitter,
        tuple(cfg.crop_size),
    )
    sampler, loader = _loader(ds, cfg, world)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    state = {"epoch": 0, "step": 0, "history": []}
    ckpt = out / "seg.pt"
    if resume and ckpt.exists():
        state = _resume(load_seg_checkpoint, ckpt, dev, net, opt)
    elif init is not None:
        _init_weights(load_seg_checkpoint, Path(init) / "seg.pt", dev, net, init_partial)
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    weight = torch.ones(len(obj_ids) + 1, device=dev)
    weight[0] = cfg.background_weight
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for epoch in range(state["epoch"], cfg.epochs):
        ds.epoch = epoch
        if sampler is not None:
            sampler.set_epoch(epoch)
        for group in opt.param_groups:
            group["lr"] = seg_lr(cfg, epoch)
        net.train()
        losses = []
        for i, (x, y) in enumerate(
            tqdm(loader, desc=f"seg epoch {epoch + 1}/{cfg.epochs}", disable=not progress or rank != 0)
        ):
            if cfg.max_steps_per_epoch and i >= cfg.max_steps_per_epoch:
                break
            x, y = x.to(dev), y.to(dev)
            with _autocast(dev, cfg.amp):
                logits = model(x, scale=1.0) if cfg.input_focal > 0 else model(x)  # SegFrames scaled them
            loss = F.cross_entropy(logits.float(), y, weight=weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            state["step"] += 1
            losses.append(float(loss.detach()))
        state["epoch"] = epoch + 1
        state["history"].append(
            {
                "epoch": epoch + 1,
                "loss": float(np.mean(losses)) if losses else None,
                "lr": seg_lr(cfg, epoch),
                "seconds": time.perf_counter() - t0,
            }
        )
        if rank == 0:
            save_seg_checkpoint(ckpt, net, obj_ids, {**state, "optimizer": opt.state_dict(), "config": asdict(cfg)})
    summary = {
        "config": asdict(cfg),
        "objects": obj_ids,
        "frames": len(ds),
        "device": str(dev),
        "seconds": time.perf_counter() - t0,
        "history": state["history"],
    }
    if rank == 0:
        (out / "train_seg_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
