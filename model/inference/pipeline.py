"""Inference: segmentation -> per-instance crops -> one pose-network batch -> voting.

The inputs are sensor data only (RGB, depth in metres, K) and, optionally, instance
masks from an external segmenter. Ground truth has no way in: this module never
imports the dataset code, and a test runs it with every ground-truth accessor
rigged to fail.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from .crops import collate, make_pose_input, to_device
from .segnet import Instance, extract_instances, seg_input

ICP_MODES = ("plane", "point")


@dataclass(frozen=True)
class PipelineConfig:
    """Every setting of the frame path; the defaults are what pose_node ships (pose_node/params.py reads them).

    :meth:`paper` is the paper's pose stage: the lowest-sigma anchor, no verification, ICP or gates.
    """

    min_area: int = 100  # segmentation regions below this are dropped [px]
    seg_min_conf: float = 0.35  # a class is an object of its region when this sure (model/inference/segnet.py)
    min_points: int = 30  # instances with fewer mask & depth pixels are skipped
    hyps_per_round: int = 128
    max_rounds: int = 20
    inlier_threshold: float = 0.99
    seed: int = 0  # voting generator seed: the same frame gives the same poses
    # depth-based verification of the top-k anchors and ICP (model/inference/refine.py; 0 = the paper's choice)
    verify_top_k: int = 10
    icp_iters: int = 5
    refine_trunc: float = 0.02  # [m] correspondences farther than this are ignored
    refine_model_points: int = 256
    # verification: + weight x refine_trunc x the fraction of model points the pose puts in front of the
    # observed depth (more than free_space_tol) — surface where the camera saw through (0 = off)
    free_space_weight: float = 1.0
    free_space_tol: float = 0.01  # [m]
    free_space_margin_px: int = 4  # the test reads the nearest depth within this many pixels (refine.py)
    polish_iters: int = 10  # more ICP steps for the kept hypothesis only
    # ICP: "plane" = point-to-plane on the model's normals; "point" = point-to-point (Kabsch) (refine.py)
    icp_mode: str = "plane"
    # verification: also ICP from the kept pose turned by 2 pi i / twin_steps about each of the model's principal
    # axes, and keep a twin that scores better (model/inference/refine.py; 0 = off)
    twin_steps: int = 8
    twin_keep: int = 4  # of the twins, only these many that score best before ICP get it (0 = all)
    # drop mask pixels whose depth is farther than depth_gate x diameter from the mask's median depth:
    # a predicted mask that bleeds onto the table or a neighbour would pull the cloud (0 = off)
    depth_gate: float = 0.5
    # skip a region whose points spread wider across the view than size_gate x the object's diameter (5th
    # to 95th percentile of x and of y, after the depth gate): a patch of floor or a larger distractor that
    # the segmentation named, which no pose of the object can explain (0 = off)
    size_gate: float = 1.5
    # the segmentation network's input is at most this many pixels, whatever the image size and focal
    # length ask for (SegNetConfig.input_focal): its time and memory have a ceiling
    max_seg_pixels: int = 1280 * 960
    # poses per detection: the kept one, then the next-best verified hypotheses (other anchors, twins) that are
    # not within ALTERNATIVE_MIN_ANGLE_DEG of a kept one or a symmetry of it, each with its confidence
    hypotheses_per_detection: int = 1
    # proposals from the depth too: regions above the support plane split at depth jumps that no segmentation
    # instance covers, each posed as its depth_proposal_classes most probable objects, and the surest pose kept
    # (model/inference/depth_segments.py); detections of one object then kept once
    depth_proposals: bool = False
    depth_proposal_classes: int = 4
    # ... only a region the segmentation thinks this likely an object (1 - its mean background probability)
    depth_proposal_min_objectness: float = 0.5

    @classmethod
    def paper(cls, **overrides) -> PipelineConfig:
        """The paper's pose stage: the lowest-sigma anchor's rotation and the voted centre, as they are.

        Segmentation and voting keep the shipped settings; ``overrides`` change any field.
        """
        off = dict(
            verify_top_k=0,
            icp_iters=0,
            polish_iters=0,
            free_space_weight=0.0,
            icp_mode="point",
            twin_steps=0,
            twin_keep=0,
            depth_gate=0.0,
            size_gate=0.0,
        )
        return cls(**{**off, **overrides})

    @property
    def refine(self):
        """The ``RefineConfig`` of verification and ICP (model/inference/refine.py)."""
        from .refine import RefineConfig

        return RefineConfig(
            top_k=max(1, self.verify_top_k),
            icp_iters=self.icp_iters,
            trunc=self.refine_trunc,
            polish_iters=self.polish_iters,
            twin_steps=self.twin_steps,
            twin_keep=self.twin_keep,
            free_space_weight=self.free_space_weight,
            free_space_tol=self.free_space_tol,
            free_space_margin_px=self.free_space_margin_px,
        )

    @property
    def refines(self) -> bool:
        """Verification or ICP runs (both need the objects' model points)."""
        return self.verify_top_k > 0 or self.icp_iters > 0


ALTERNATIVE_MIN_ANGLE_DEG = 20.0  # a next-best pose must turn at least this far from every kept one


@dataclass(frozen=True)
class Hypothesis:
    """A next-best pose of a detection (``Detection.alternatives``)."""

    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]
    confidence: float  # the ConfidenceModel's p(right) of this pose; NaN without one


class Cancelled(Exception):
    """Raised by an ``estimate(check=)`` callback to abandon the frame in progress (shutdown, deactivate)."""


@dataclass(frozen=True)
class InferenceOptions:
    """How the two networks run (fixed for a pipeline's life; docs/benchmarks.md measures them).

    precision: "fp32", or autocast to "bf16" / "fp16" (fp16 on CUDA only). Only the networks
    run in it: their outputs come back as float32, and voting, ICP and the poses stay
    float32. channels_last: NHWC convolutions (faster on tensor cores and oneDNN).
    compile: torch.compile mode of both networks ("none", "default", "reduce-overhead" =
    CUDA graphs, "max-autotune"); the pose batch is then padded to a power of two, so a
    handful of shapes cover every instance count.
    """

    precision: str = "fp32"
    channels_last: bool = False
    compile: str = "none"


PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
COMPILE_MODES = ("none", "default", "reduce-overhead", "max-autotune")


@dataclass(frozen=True, eq=False)
class Detection:
    obj_id: int
    class_idx: int
    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]
    sigma: float  # the chosen anchor's predicted normalised error
    sigma_all: np.ndarray  # A
    anchor: int
    inlier_ratio: float
    inlier_count: int
    valid_points: int  # mask & valid depth pixels of the instance
    degenerate: bool  # voting could not fix a centre: never publish
    box: tuple[int, int, int, int]
    seg_score: float
    fit_residual_m: float = float("nan")  # mean observed->model distance after refinement (when on)
    # the pose is a twin's (model/inference/refine.py): turned away from the anchor whose sigma is reported
    from_twin: bool = False
    # the pose is the prior's (PosePipeline.estimate's priors: a track's), refined; it fitted better than the anchors'
    from_prior: bool = False
    # p(the pose is right) from the checkpoint's ConfidenceModel (model/inference/confidence.py); NaN without one
    confidence: float = float("nan")
    features: np.ndarray | None = None  # model/inference/confidence.py's FEATURES, when the pipeline computes them
    # the spread [m] of the voting inliers' lines about the voted centre (model/inference/uncertainty.py)
    vote_spread_m: float = float("nan")
    # model/inference/uncertainty.py's FEATURES, and the 6 x 6 pose covariance [m^2, rad^2; x y z, rotation
    # about X Y Z, camera frame] from the checkpoint's CovarianceModel (None without one)
    covariance_features: np.ndarray | None = None
    covariance: np.ndarray | None = None
    # the next-best distinct poses, best first (PipelineConfig.hypotheses_per_detection - 1 at most)
    alternatives: tuple[Hypothesis, ...] = ()


def detection_score(d) -> float:
    """A detection's score in [0, 1] (BOP results, ~/detections): its confidence, else 1 - sigma (no confidence
    model); ``d``: anything with ``confidence`` and ``sigma``."""
    return float(d.confidence) if np.isfinite(d.confidence) else float(np.clip(1.0 - d.sigma, 0.0, 1.0))


def most_confident_first(detections: list) -> list:
    """Detections by falling confidence; by rising sigma where they have none (no confidence model)."""
    return sorted(detections, key=lambda d: (-d.confidence if np.isfinite(d.confidence) else 0.0, d.sigma))


@dataclass(frozen=True)
class PublishThresholds:
    """pose_node's publish thresholds; the defaults are the node's (max_sigma, min_inlier_ratio, ...).

    ``min_confidence`` > 0 needs the checkpoint's confidence model: a detection without a confidence
    is then not published.
    """

    max_sigma: float = 0.5
    min_inlier_ratio: float = 0.2
    min_seg_score: float = 0.6
    min_confidence: float = 0.5

    def reason(self, d: Detection) -> str | None:
        """Why detection ``d`` is not published, or None when it passes every threshold."""
        if d.degenerate:
            return "degenerate voting"
        if d.sigma > self.max_sigma:
            return f"sigma {d.sigma:.3f} > max_sigma {self.max_sigma}"
        if d.inlier_ratio < self.min_inlier_ratio:
            return f"inlier ratio {d.inlier_ratio:.2f} < min_inlier_ratio {self.min_inlier_ratio}"
        if d.seg_score < self.min_seg_score:
            return f"segmentation score {d.seg_score:.2f} < min_seg_score {self.min_seg_score}"
        if self.min_confidence > 0 and not d.confidence >= self.min_confidence:  # NaN (no model): not published
            return f"confidence {d.confidence:.2f} < min_confidence {self.min_confidence}"
        return None

    def accepts(self, d: Detection) -> bool:
        return self.reason(d) is None


@dataclass(frozen=True, eq=False)
class Skipped:
    """An instance that could not be estimated, and why (for diagnostics)."""

    obj_id: int
    box: tuple[int, int, int, int]
    reason: str


def _duplicate_score(d: Detection) -> float:
    """Which of two detections of one object to keep: the confidence, else the segmentation score."""
    if d.degenerate:
        return float("-inf")
    c = d.confidence
    return float(c) if c is not None and np.isfinite(c) else float(d.seg_score)


class PosePipeline:
    def __init__(
        self,
        seg_net,
        pose_net,
        obj_ids: list[int],
        cfg: PipelineConfig = PipelineConfig(),
        device="cpu",
        model_points: list | None = None,
        options: InferenceOptions = InferenceOptions(),
        symmetries: list[tuple] | None = None,
        confidence=None,
        covariance=None,
    ):
        """``obj_ids[i]`` is the BOP id of pose-net row i and of segmentation class i + 1.

        ``model_points[i]``: M x 3 model points [m] of row i, needed for verification / ICP.
        ``symmetries[i]``: row i's declared symmetries, (discrete 4 x 4 transforms, continuous axis or
        None) as ``CheckpointObject.symmetry`` gives them: twin hypotheses that are symmetries of the
        object are skipped (model/inference/refine.py).
        ``confidence``: a ``ConfidenceModel`` (model/inference/confidence.py; needs ``model_points``) that gives
        each detection its ``confidence``.
        ``covariance``: a ``CovarianceModel`` (model/inference/uncertainty.py; needs ``model_points``) that gives
        each detection its ``covariance``.
        """
        device = torch.device(device)
        if options.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {options.precision!r}")
        if options.precision == "fp16" and device.type != "cuda":
            raise ValueError("precision fp16 needs CUDA; on CPU use bf16 (or fp32)")
        if options.compile not in COMPILE_MODES:
            raise ValueError(f"compile must be one of {COMPILE_MODES}, got {options.compile!r}")
        if pose_net.cfg.n_objects != len(obj_ids):
            raise ValueError(f"pose net has {pose_net.cfg.n_objects} object rows but {len(obj_ids)} obj_ids given")
        if symmetries is not None and len(symmetries) != len(obj_ids):
            raise ValueError(f"{len(symmetries)} symmetry entries for {len(obj_ids)} objects")
        self._symmetry = None  # every row's (discrete rotations, continuous axis), built once
        # the same per row in numpy for the pose-level choices: (discrete 3 x 3 rotations, continuous axis or None)
        self._symmetries = [
            (
                [np.asarray(T, dtype=np.float64).reshape(4, 4)[:3, :3] for T in s[0] or ()],
                None if s[1] is None else np.asarray(s[1], dtype=np.float64),
            )
            for s in symmetries or ()
        ]
        if symmetries is not None:
            from .refine import symmetry_tensors

            self._symmetry = symmetry_tensors(symmetries, list(range(len(obj_ids))), device)
        self.model_points = None
        if model_points is not None:
            if len(model_points) != len(obj_ids):
                raise ValueError(f"{len(model_points)} model point sets for {len(obj_ids)} objects")
            self.model_points = [torch.as_tensor(np.asarray(m), dtype=torch.float32) for m in model_points]
            self.diameters = [float(torch.cdist(m, m).max()) for m in self.model_points]
        if confidence is not None and model_points is None:
            raise ValueError("a confidence model reads the posed model points: pass model_points")
        if covariance is not None and model_points is None:
            raise ValueError("a covariance model reads the objects' diameters: pass model_points")
        self.confidence = confidence
        self.covariance = covariance
        self.pose_features = False  # each Detection's features even without a confidence model (evaluate)
        fmt = torch.channels_last if options.channels_last else torch.contiguous_format
        self.seg_net = seg_net.to(device, memory_format=fmt).eval() if seg_net is not None else None
        self.pose_net = pose_net.to(device, memory_format=fmt).eval()
        self.options, self._fmt, self._amp = options, fmt, PRECISIONS[options.precision]
        if options.compile != "none":  # in place: predict() and segment() call the compiled modules
            self.pose_net.compile(mode=options.compile, dynamic=False)
            if self.seg_net is not None:
                self.seg_net.compile(mode=options.compile, dynamic=False)
        self.obj_ids = list(obj_ids)
        self._model_cache: dict[tuple[int, int], torch.Tensor] = {}  # (row, m) -> m model points
        self._normal_cache: dict[tuple[int, int], torch.Tensor] = {}  # (row, m) -> their surface normals
        self._spacing_cache: dict[int, torch.Tensor] = {}  # row -> tracking's model points' spacing
        self._grid_cache: dict[tuple, object] = {}  # (row, model points, pad) -> tracking's nearest.NearestGrid
        self.device = device
        self.cfg = cfg  # checked by the setter
        # seconds per stage of the last segment() / estimate() call (benchmarks, node diagnostics);
        # on CUDA each stage ends with a synchronize only when ``sync_timings`` is set
        self.last_timings: dict[str, float] = {}
        self.sync_timings = False

    @classmethod
    def from_checkpoint(
        cls,
        directory,
        cfg: PipelineConfig = PipelineConfig(),
        device="cpu",
        options: InferenceOptions = InferenceOptions(),
        confidence: bool = True,
        segmentation: bool = True,
    ) -> PosePipeline:
        """The pipeline of a checkpoint directory (model/inference/checkpoint.py), ready to run.

        Loads pose.pt, seg.pt when present and ``segmentation`` is set, and confidence.json and
        covariance.json when present and ``confidence`` is set; every object's model points and symmetries
        come from pose.pt. The result also has ``objects`` (``CheckpointObject`` per pose-net row), ``checkpoint`` (the
        directory) and ``pose_meta`` (pose.pt's plain-data header: code version, training state).
        """
        from pathlib import Path

        from .checkpoint import CheckpointObject, load_checkpoint_dir
        from .confidence import load_confidence
        from .uncertainty import load_covariance

        directory = Path(directory)
        pose, pose_meta, seg, _ = load_checkpoint_dir(directory, device)
        objects = [CheckpointObject.from_entry(e) for e in pose_meta["objects"]]
        pipe = cls(
            seg if segmentation else None,
            pose,
            [o.obj_id for o in objects],
            cfg,
            device,
            model_points=[o.model_points for o in objects],
            options=options,
            symmetries=[o.symmetry for o in objects],
            confidence=load_confidence(directory) if confidence else None,
            covariance=load_covariance(directory) if confidence else None,
        )
        pipe.objects, pipe.checkpoint = objects, directory
        pipe.pose_meta = {k: v for k, v in pose_meta.items() if k != "objects"}
        return pipe

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=self._amp or torch.float32, enabled=self._amp is not None)

    def _predict(self, batch):
        """The pose network on one batch, in the options' precision / layout / padding."""
        n = batch.rgb.shape[0]
        if self.options.compile != "none":  # a power-of-two batch: few shapes to compile (and capture)
            pad = (1 << (n - 1).bit_length()) - n
            if pad:
                batch = type(batch)(*(torch.cat([x, x[:1].expand(pad, *x.shape[1:])]) for x in batch))
        rgb = batch.rgb.contiguous(memory_format=self._fmt)
        with self._autocast():
            pred = self.pose_net.predict(rgb, batch.points, batch.choose, batch.obj_idx)
        return type(pred)(*(x[:n] if x is not None else None for x in pred))

    def _lap(self, stage: str, t0: float) -> float:
        if self.sync_timings and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        self.last_timings[stage] = t1 - t0
        return t1

    @property
    def cfg(self) -> PipelineConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: PipelineConfig) -> None:
        """Also at run time (the node's parameter updates): refinement needs model points."""
        if (cfg.refines or cfg.depth_gate > 0 or cfg.size_gate > 0) and self.model_points is None:
            raise ValueError(
                "verify_top_k / icp_iters / depth_gate / size_gate need the objects' model points "
                "(PosePipeline model_points=)"
            )
        if cfg.twin_steps < 0 or cfg.twin_keep < 0:
            raise ValueError(
                f"twin_steps and twin_keep must be >= 0 (0 = off / all), got {cfg.twin_steps} and {cfg.twin_keep}"
            )
        if cfg.icp_mode not in ICP_MODES:
            raise ValueError(f"icp_mode must be one of {', '.join(ICP_MODES)}, got {cfg.icp_mode!r}")
        self._cfg = cfg

    def _gate(self, mask: np.ndarray, depth_m: np.ndarray, row: int, cfg: PipelineConfig | None = None) -> np.ndarray:
        cfg = cfg or self.cfg
        valid = mask & (depth_m > 0)
        if cfg.depth_gate <= 0 or not valid.any():
            return mask
        z = depth_m[valid]  # the mask's pixels only: a full-image pass per instance costs ~1 ms
        near = np.abs(z - np.median(z)) < cfg.depth_gate * self.diameters[row]
        if near.sum() < cfg.min_points:
            return mask
        kept = np.zeros_like(valid)
        kept[valid] = near
        return kept

    def _size_gate(
        self, mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, row: int, cfg: PipelineConfig | None = None
    ) -> None:
        """ValueError (the instance is skipped, with this reason) when the region is wider than the object."""
        cfg = cfg or self.cfg
        if cfg.size_gate <= 0:
            return
        v, u = np.nonzero(mask & (depth_m > 0))
        if u.size < cfg.min_points:
            return  # make_pose_input says why
        z = depth_m[v, u]
        x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
        spread = max(np.subtract(*np.percentile(x, [95, 5])), np.subtract(*np.percentile(y, [95, 5])))
        if spread > cfg.size_gate * self.diameters[row]:
            raise ValueError(
                f"region spans {spread * 1000:.0f} mm, more than size_gate {cfg.size_gate} x the "
                f"object's diameter ({self.diameters[row] * 1000:.0f} mm)"
            )

    def _model_batch(self, rows: list[int], m: int, normals: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The rows' m model points (B x m x 3) and, with ``normals``, their surface normals (B x m x 3)."""
        from .refine import model_normals

        for r in rows:
            need_pts, need_nrm = (r, m) not in self._model_cache, normals and (r, m) not in self._normal_cache
            if need_pts or need_nrm:  # once per object, not per frame
                pts = self.model_points[r]
                pick = torch.linspace(0, len(pts) - 1, min(m, len(pts))).round().long()  # deterministic spread
                if need_pts:
                    self._model_cache[r, m] = pts[pick].to(self.device)
                if need_nrm:  # from all points (denser neighbourhoods), then the same pick
                    self._normal_cache[r, m] = model_normals(pts)[pick].to(self.device)
        pts = torch.stack([self._model_cache[r, m] for r in rows])
        return pts, torch.stack([self._normal_cache[r, m] for r in rows]) if normals else None

    @torch.no_grad()
    def segment(
        self, rgb: np.ndarray, depth_m: np.ndarray | None = None, K: np.ndarray | None = None
    ) -> list[Instance]:
        """Instances of one frame; depth and K are needed when the network takes depth (SegNetConfig)."""
        if self.seg_net is None:
            raise ValueError("PosePipeline has no segmentation network: pass instances explicitly")
        t0 = time.perf_counter()
        cfg = self.cfg
        x = to_device(torch.from_numpy(seg_input(self.seg_net.cfg, rgb, depth_m, K))[None], self.device)
        # the focal length sets the scale (SegNetConfig.input_focal); max_seg_pixels bounds what it costs
        H, W = rgb.shape[:2]
        scale = min(self.seg_net.input_scale_for(K), (cfg.max_seg_pixels / float(H * W)) ** 0.5)
        with self._autocast():
            logits = self.seg_net(x.contiguous(memory_format=self._fmt), scale=scale)
        out = extract_instances(logits[0], min_area=cfg.min_area, min_conf=cfg.seg_min_conf)
        if cfg.depth_proposals and depth_m is not None and K is not None:
            from .depth_segments import depth_segments, named_segments

            probs = torch.softmax(logits[0].detach().float(), 0).cpu().numpy()
            segments = depth_segments(depth_m, K, min_area=cfg.min_area, seed=cfg.seed)
            out = out + named_segments(
                segments,
                probs,
                cfg.seg_min_conf,
                out,
                top_k=cfg.depth_proposal_classes,
                min_objectness=cfg.depth_proposal_min_objectness,
            )
        self._lap("segmentation", t0)
        return out

    @torch.no_grad()
    def estimate(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        K: np.ndarray,
        instances: list[Instance] | None = None,
        check: Callable[[], None] | None = None,
        priors: list[Detection] | None = None,
        prior_gate: float = 0.5,
        config: PipelineConfig | None = None,
    ) -> tuple[list[Detection], list[Skipped]]:
        """Poses of every instance in one frame; ``instances`` overrides the segmentation network.

        ``check`` is called between stages: it raises (e.g. :class:`Cancelled`) to abandon the frame.
        ``priors``: poses known for this frame (tracks followed onto it). An instance's prior is the one of
        its object nearest its voted centre, within ``prior_gate`` diameters; it competes in the
        verification with the network's anchors (refine.verify_and_refine), and ``Detection.from_prior``
        says when it won. ``config``: this frame's settings in place of ``self.cfg``.

        Instances of one group (``Instance.group``: a depth segment posed as several classes;
        depth_segments.named_segments) are first posed with a quick verification (at most 3 anchors, no twins, no
        polish); only each group's surest member goes on to the full one.
        """
        from voting_cuda import ransac_vote

        from .uncertainty import vote_spread

        check = check or (lambda: None)
        if instances is None:
            instances = self.segment(rgb, depth_m, K)
            check()
        cfg = config or self.cfg  # one frame, one configuration (the node may set another meanwhile)
        t0 = time.perf_counter()
        quick = any(i.group >= 0 for i in instances)
        if quick:
            instances = self._surest_classes(rgb, depth_m, K, instances, cfg, check)
        for stage in ("crops", "pose_net", "voting", "refine", "confidence", "proposal_classes"):
            self.last_timings.pop(stage, None)
        if quick:
            self._lap("proposal_classes", t0)
        t0 = time.perf_counter()
        inputs, kept, skipped = [], [], []
        c = self.pose_net.cfg
        for inst in instances:
            obj_id = self.obj_ids[inst.class_id - 1] if 0 < inst.class_id <= len(self.obj_ids) else -1
            if obj_id < 0:
                skipped.append(Skipped(obj_id, inst.box, f"class {inst.class_id} is not a known object"))
                continue
            try:
                mask = self._gate(inst.mask, depth_m, inst.class_id - 1, cfg)
                self._size_gate(mask, depth_m, K, inst.class_id - 1, cfg)
                inp = make_pose_input(
                    rgb, depth_m, K, mask, n_points=c.n_points, crop_size=c.crop_size, min_points=cfg.min_points
                )
            except ValueError as exc:
                skipped.append(Skipped(obj_id, inst.box, str(exc)))
                continue
            inputs.append(inp)
            kept.append(inst)
        if not inputs:
            return [], skipped
        batch = collate(inputs, [i.class_id - 1 for i in kept], device=self.device)
        t0 = self._lap("crops", t0)
        check()
        pred = self._predict(batch)
        t0 = self._lap("pose_net", t0)
        check()
        gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        vote = ransac_vote(
            batch.points,
            pred.directions,
            hyps_per_round=cfg.hyps_per_round,
            max_rounds=cfg.max_rounds,
            inlier_threshold=cfg.inlier_threshold,
            generator=gen,
        )
        spread = vote_spread(batch.points.float(), pred.directions.float(), vote.center.float(), cfg.inlier_threshold)
        t0 = self._lap("voting", t0)
        check()
        R, t, anchor = pred.R, vote.center, pred.anchor
        refine_info = {}
        residual = torch.full((len(kept),), float("nan"))
        if cfg.refines:
            from .refine import verify_and_refine

            rows = [i.class_id - 1 for i in kept]
            sym = None if self._symmetry is None else tuple(x[rows] for x in self._symmetry)
            model, normals = self._model_batch(rows, cfg.refine_model_points, normals=cfg.icp_mode == "plane")
            valid = torch.ones(batch.points.shape[:2], dtype=torch.bool, device=self.device)
            fs = {}
            if cfg.free_space_weight > 0:
                depth = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))
                fs = dict(
                    depth=to_device(depth, self.device),
                    K=torch.as_tensor(np.asarray(K, dtype=np.float32), device=self.device),
                )
            prior = self._priors(rows, vote.center, priors or [], prior_gate)
            R, t, anchor, residual = verify_and_refine(
                batch.points.float(),
                valid,
                pred.quats.float(),
                pred.sigma.float(),
                vote.center.float(),
                model,
                cfg.refine,
                normals=normals,
                info=refine_info,
                symmetry=sym,
                prior=prior,
                **fs,
            )
            t = torch.where(vote.degenerate[:, None], vote.center, t)  # no centre, nothing to refine from
            t0 = self._lap("refine", t0)
            check()
        out = []
        for i, (inst, inp) in enumerate(zip(kept, inputs, strict=True)):
            a = int(anchor[i])
            out.append(
                Detection(
                    obj_id=self.obj_ids[inst.class_id - 1],
                    class_idx=inst.class_id - 1,
                    R_m2c=R[i].double().cpu().numpy(),
                    t_m2c=t[i].double().cpu().numpy(),
                    sigma=float(pred.sigma[i, a]),
                    sigma_all=pred.sigma[i].cpu().numpy(),
                    anchor=a,
                    inlier_ratio=float(vote.inlier_ratio[i]),
                    inlier_count=int(vote.inlier_count[i]),
                    valid_points=inp.n_valid,
                    degenerate=bool(vote.degenerate[i]),
                    box=inst.box,
                    seg_score=inst.score,
                    fit_residual_m=float(residual[i]),
                    from_twin=bool(refine_info["from_twin"][i]) if "from_twin" in refine_info else False,
                    from_prior=bool(refine_info["from_prior"][i]) if "from_prior" in refine_info else False,
                    vote_spread_m=float(spread[i]),
                )
            )
        if self.model_points is not None:
            out = [self._with_covariance(d) for d in out]
        if self.confidence is not None or self.pose_features:
            out = [self._with_confidence(d, inst.mask, depth_m, K) for d, inst in zip(out, kept, strict=True)]
        if cfg.hypotheses_per_detection > 1 and "candidates" in refine_info:
            cands = [x.cpu() for x in refine_info["candidates"]]
            out = [
                self._with_alternatives(d, i, cands, inst.mask, depth_m, K, cfg.hypotheses_per_detection - 1)
                for i, (d, inst) in enumerate(zip(out, kept, strict=True))
            ]
        if self.confidence is not None or self.pose_features or cfg.hypotheses_per_detection > 1:
            self._lap("confidence", t0)
        if cfg.depth_proposals and self.model_points is not None:  # a SegNet instance and a depth segment of one
            # object: keep the surer pose
            from .depth_segments import one_per_object

            diameters = dict(zip(self.obj_ids, self.diameters, strict=True))
            out = one_per_object(out, diameters, _duplicate_score)
        return out, skipped

    def _surest_classes(self, rgb, depth_m, K, instances: list[Instance], cfg: PipelineConfig, check) -> list:
        """``instances`` with each group cut to its member whose quick pose is the most confident."""
        from .depth_segments import surest_of_groups

        grouped = [i for i in instances if i.group >= 0]
        quick = replace(cfg, verify_top_k=min(cfg.verify_top_k, 3), twin_steps=0, polish_iters=0, depth_proposals=False)
        # posed as plain instances (no group): the quick pass is one estimate, not another round of this
        dets, _ = self.estimate(rgb, depth_m, K, [i._replace(group=-1) for i in grouped], check, config=quick)
        group_of = {(i.box, i.class_id): i.group for i in grouped}
        dets = surest_of_groups(dets, [group_of[(d.box, d.class_idx + 1)] for d in dets], _duplicate_score)
        won = {(d.box, d.class_idx + 1) for d in dets}
        return [i for i in instances if i.group < 0 or (i.box, i.class_id) in won]

    def track(
        self, depth_m: np.ndarray, K: np.ndarray, tracks: list[Detection], cfg=None, motion=None
    ) -> list[Detection | str]:
        """Each of ``tracks`` (detections of an earlier frame) followed on this frame's depth without the
        networks (model/inference/tracker.py): its updated Detection (new pose, residual and covariance;
        the detection's scores carried over), or why it is lost (a str). Symmetric objects keep the
        equivalent nearest their last pose. ``motion``: a tracker.CommonMotion whose prediction starts each
        track's ICP."""
        from .tracker import TrackConfig, nearest_equivalent, track_step

        cfg = cfg or TrackConfig()
        if not tracks:
            return []
        t0 = time.perf_counter()
        rows = [d.class_idx for d in tracks]
        model, normals = self._model_batch(rows, cfg.model_points, normals=True)
        depth = to_device(torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32)), self.device)
        Kt = torch.as_tensor(np.asarray(K, dtype=np.float32), device=self.device)
        from .refine import point_spacing

        for r in set(rows) - set(self._spacing_cache):  # once per object
            self._spacing_cache[r] = point_spacing(model[rows.index(r)])
        spacing = torch.stack([self._spacing_cache[r] for r in rows])
        grids = self.tracking_grids(rows, cfg)
        starts = [(d.R_m2c, d.t_m2c) if motion is None else motion.predict(d.R_m2c, d.t_m2c) for d in tracks]
        stages: dict[str, float] = {}
        steps = track_step(depth, Kt, list(model), list(normals), starts, cfg, spacing, grids, stages)
        out = []
        for d, s in zip(tracks, steps, strict=True):
            if s.lost is not None:
                out.append(s.lost)
                continue
            disc, axis = self.symmetry_of(d.class_idx)
            R = nearest_equivalent(s.R_m2c, d.R_m2c, disc, axis)
            moved = replace(
                d,
                R_m2c=R,
                t_m2c=s.t_m2c,
                fit_residual_m=s.residual,
                valid_points=s.points,
            )
            out.append(self._with_covariance(moved) if self.model_points is not None else moved)
        self.last_timings = {"track": time.perf_counter() - t0, **{f"track_{k}": v for k, v in stages.items()}}
        return out

    def tracking_grids(self, rows: list[int] | None = None, cfg=None) -> list:
        """The nearest-point lookups (nearest.NearestGrid) of objects ``rows`` (default: all) for tracking
        with ``cfg``, built on first use and kept (0.2-0.7 s an object on a CPU: a caller that must not
        stall its first tracked frame calls this up front)."""
        from .nearest import NearestGrid
        from .tracker import TrackConfig, grid_pad

        cfg = cfg or TrackConfig()
        rows = list(range(len(self.objects))) if rows is None else rows
        pad = grid_pad(cfg)
        out = []
        for r in rows:
            key = (r, cfg.model_points, pad)
            if key not in self._grid_cache:
                model, _ = self._model_batch([r], cfg.model_points)
                self._grid_cache[key] = NearestGrid(model[0], pad)
            out.append(self._grid_cache[key])
        return out

    def _priors(self, rows: list[int], centres: torch.Tensor, priors: list[Detection], gate: float):
        """``estimate``'s priors as verify_and_refine's (R B x 3 x 3, t B x 3, has B), or None without any."""
        if not priors:
            return None
        B = len(rows)
        R = torch.eye(3).repeat(B, 1, 1)
        t = centres.detach().float().cpu().clone()
        has = torch.zeros(B, dtype=torch.bool)
        for i, r in enumerate(rows):
            c = t[i].double().numpy()
            near = [p for p in priors if p.class_idx == r and np.linalg.norm(p.t_m2c - c) <= gate * self.diameters[r]]
            if near:
                p = min(near, key=lambda p: np.linalg.norm(p.t_m2c - c))
                R[i], t[i], has[i] = torch.from_numpy(p.R_m2c).float(), torch.from_numpy(p.t_m2c).float(), True
        if not bool(has.any()):
            return None
        return R.to(self.device), t.to(self.device), has.to(self.device)

    def symmetry_of(self, row: int) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Object ``row``'s discrete symmetry rotations (3 x 3, identity left out) and continuous axis (or None)."""
        return self._symmetries[row] if self._symmetries else ([], None)

    def _equivalent_angle(self, row: int, Ra: np.ndarray, Rb: np.ndarray) -> float:
        """The angle [deg] between two rotations of object ``row``, the nearest of its symmetries taken
        (about a continuous axis: the angle between the posed axes)."""
        from .tracker import nearest_equivalent

        E = nearest_equivalent(Rb, Ra, *self.symmetry_of(row))
        return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ E) - 1) / 2, -1.0, 1.0))))

    def _with_alternatives(self, d: Detection, i: int, cands, mask, depth_m, K, n: int) -> Detection:
        R_c, t_c, score, _, fit = (x[i] for x in cands)
        kept, alts = [d.R_m2c], []
        for j in torch.argsort(score).tolist():
            if len(alts) == n or not torch.isfinite(score[j]):
                break
            R = R_c[j].double().numpy()
            if min(self._equivalent_angle(d.class_idx, K0, R) for K0 in kept) < ALTERNATIVE_MIN_ANGLE_DEG:
                continue
            t = t_c[j].double().numpy()
            conf = float("nan")
            if self.confidence is not None:
                alt = replace(d, R_m2c=R, t_m2c=t, fit_residual_m=float(fit[j]))
                conf = self._with_confidence(alt, mask, depth_m, K).confidence
            kept.append(R)
            alts.append(Hypothesis(R, t, conf))
        alts.sort(key=lambda h: -h.confidence if np.isfinite(h.confidence) else 0.0)
        return replace(d, alternatives=tuple(alts))

    def _with_covariance(self, d: Detection) -> Detection:
        from .uncertainty import covariance_features

        r = d.class_idx
        feats = covariance_features(
            d.sigma,
            d.fit_residual_m,
            d.valid_points,
            d.vote_spread_m,
            float(np.linalg.norm(d.t_m2c)),
            self.diameters[r],
        )
        cov = None
        if self.covariance is not None and not d.degenerate:
            cov = self.covariance.covariance(feats, d.t_m2c, d.R_m2c, self.symmetry_of(r)[1])
        return replace(d, covariance_features=feats, covariance=cov)

    def _with_confidence(self, d: Detection, mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Detection:
        from .confidence import pose_features

        r = d.class_idx
        feats = pose_features(
            d.R_m2c,
            d.t_m2c,
            mask,
            depth_m,
            K,
            self.model_points[r].double().numpy(),
            self.diameters[r],
            d.seg_score,
            d.sigma,
            d.inlier_ratio,
            d.fit_residual_m,
            d.valid_points,
            box=d.box,
        )
        conf = self.confidence(feats) if self.confidence is not None else float("nan")
        return replace(d, confidence=conf, features=feats)
