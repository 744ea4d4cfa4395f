"""The frame path, ``PosePipeline.estimate``, as its stages: propose (segmentation) -> crop (crops.py)
-> pose net -> vote (vote.py) -> verify and refine (refine.py) -> score (score.py); ``track`` follows
known poses on the depth alone (tracker.py).

The inputs are sensor data only (RGB, depth in metres, K) and, optionally, instance
masks from an external segmenter. Ground truth has no way in: no inference module
imports the dataset code, and a test runs it with every ground-truth accessor
rigged to fail.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .checkpoint import CheckpointObject, load_checkpoint_dir
from .confidence import load_confidence
from .config import COMPILE_MODES, ICP_MODES, PRECISIONS, InferenceOptions, PipelineConfig
from .crops import crop, to_device
from .depth_segments import depth_segments, named_segments, one_per_object, other_classes, surest_of_groups
from .nearest import NearestGrid
from .refine import Verified, model_normals, symmetry_tensors, verify
from .results import Detection, Skipped, duplicate_score
from .score import Scorer, detections
from .segnet import Instance, extract_instances, seg_input
from .symmetry import nearest_equivalent
from .tracker import TrackConfig, grid_pad, point_spacing, track_step
from .uncertainty import load_covariance
from .vote import vote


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
            self._symmetry = symmetry_tensors(symmetries, list(range(len(obj_ids))), device)
        self.model_points, self.diameters = None, None
        if model_points is not None:
            if len(model_points) != len(obj_ids):
                raise ValueError(f"{len(model_points)} model point sets for {len(obj_ids)} objects")
            self.model_points = [torch.as_tensor(np.asarray(m), dtype=torch.float32) for m in model_points]
            self.diameters = [float(torch.cdist(m, m).max()) for m in self.model_points]
        if confidence is not None and model_points is None:
            raise ValueError("a confidence model reads the posed model points: pass model_points")
        if covariance is not None and model_points is None:
            raise ValueError("a covariance model reads the objects' diameters: pass model_points")
        # the scoring stage's per-row data and models (model/inference/score.py); None without model points
        self.scorer = (
            None
            if self.model_points is None
            else Scorer(self.model_points, self.diameters, self._symmetries, confidence, covariance)
        )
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
        # from_checkpoint's: a CheckpointObject per row, the directory, pose.pt's header
        self.objects: list[CheckpointObject] = []
        self.checkpoint: Path | None = None
        self.pose_meta: dict = {}
        self._model_cache: dict[tuple[int, int], torch.Tensor] = {}  # (row, m) -> m model points
        self._normal_cache: dict[tuple[int, int], torch.Tensor] = {}  # (row, m) -> their surface normals
        self._track_cache: dict[tuple, tuple] = {}  # (row, model points) -> tracking's points, normals, spacing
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

    def _lap(self, stage: str, t0: float, check: Callable[[], None] | None = None) -> float:
        """Stage ``stage`` took since ``t0`` (in ``last_timings``); then ``check`` (estimate's). Returns now."""
        if self.sync_timings and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        self.last_timings[stage] = t1 - t0
        if check is not None:
            check()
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

    def _model_batch(self, rows: list[int], m: int, normals: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The rows' m model points (B x m x 3) and, with ``normals``, their surface normals (B x m x 3)."""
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
        # the focal length sets the scale (SegNetConfig.input_focal); max_working_pixels bounds what it costs
        scale = self.seg_net.frame_scale(K, rgb.shape[:2], cfg.max_working_pixels)
        with self._autocast():
            logits = self.seg_net(x.contiguous(memory_format=self._fmt), scale=scale)
        out = extract_instances(logits[0], min_area=cfg.min_area, min_conf=cfg.seg_min_conf)
        depth = cfg.depth_proposals and depth_m is not None and K is not None
        if depth or cfg.instance_classes > 1:
            probs = torch.softmax(logits[0].detach().float(), 0).cpu().numpy()
        seg_instances = out
        if cfg.instance_classes > 1:
            out = other_classes(out, probs, cfg.instance_classes, cfg.instance_classes_below)
        if depth:
            segments = depth_segments(depth_m, K, min_area=cfg.min_area, seed=cfg.seed)
            proposals = named_segments(
                segments,
                probs,
                cfg.seg_min_conf,
                seg_instances,
                top_k=cfg.depth_proposal_classes,
                min_objectness=cfg.depth_proposal_min_objectness,
            )
            first = 1 + max((i.group for i in out), default=-1)
            out = out + [p._replace(group=p.group + first) if p.group >= 0 else p for p in proposals]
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
        """Poses of every instance in one frame (``instances``: in place of the segmentation's), stage by stage,
        each timed in ``last_timings``. ``check`` is called between stages and raises to abandon the frame
        (:class:`Cancelled`). ``priors``: poses known for this frame (tracks): an instance's is its object's
        nearest its voted centre within ``prior_gate`` diameters, verified beside the network's anchors
        (``Detection.from_prior`` when it won). ``config``: this frame's settings in place of ``self.cfg``."""
        check = check or (lambda: None)
        cfg = config or self.cfg  # one frame, one configuration (the node may set another meanwhile)
        instances = self._propose(rgb, depth_m, K, instances, cfg, check)
        t0, c = time.perf_counter(), self.pose_net.cfg
        crops = crop(
            instances, rgb, depth_m, K, self.obj_ids, self.diameters, c.n_points, c.crop_size, cfg, self.device
        )
        if crops.batch is None:
            return [], crops.skipped
        t0 = self._lap("crops", t0, check)
        pred = self._predict(crops.batch)
        t0 = self._lap("pose_net", t0, check)
        votes = vote(crops.batch.points, pred.directions, cfg)
        t0 = self._lap("voting", t0, check)
        verified = self._verify(crops, pred, votes, depth_m, K, cfg, priors, prior_gate)
        if cfg.refines:
            t0 = self._lap("refine", t0, check)
        return self._score(crops, pred, votes, verified, depth_m, K, cfg, t0), crops.skipped

    def warm_up(self, height: int = 480, width: int = 640) -> float:
        """One detection of a made-up frame (a box on a tilted table, seen at 600 px focal length), so that the
        first calls' one-time costs (lazy imports inside torch, the allocator's first blocks, on CUDA its
        kernel choices: ~0.9 s on 2 CPU cores) are paid now and not by the first frame. Returns its seconds;
        ``last_timings`` is left as it was."""
        t0, timings = time.perf_counter(), dict(self.last_timings)
        K = np.array([[600.0, 0.0, width / 2], [0.0, 600.0, height / 2], [0.0, 0.0, 1.0]])
        depth = np.repeat(np.linspace(0.6, 0.9, height, dtype=np.float32)[:, None], width, axis=1)
        y0, x0 = height // 2 - 40, width // 2 - 40
        depth[y0 : y0 + 80, x0 : x0 + 80] -= 0.05
        rgb = np.full((height, width, 3), 128, np.uint8)
        rgb[y0 : y0 + 80, x0 : x0 + 80] = (200, 60, 40)
        if self.seg_net is not None:
            self.segment(rgb, depth, K)
        mask = np.zeros((height, width), bool)
        mask[y0 : y0 + 80, x0 : x0 + 80] = True
        self.estimate(rgb, depth, K, instances=[Instance(1, mask, (x0, y0, x0 + 80, y0 + 80), 1.0, int(mask.sum()))])
        self.last_timings = timings
        return time.perf_counter() - t0

    def _score(self, crops, pred, votes, verified, depth_m, K, cfg: PipelineConfig, t0: float) -> list[Detection]:
        """The score stage: Detections with covariance, confidence and alternatives (score.py); of a SegNet
        instance and a depth segment of one object, the surer."""
        out = detections(crops, pred, votes, verified, self.obj_ids)
        if self.scorer is not None:
            out = self.scorer(out, crops, verified, depth_m, K, cfg, self.pose_features)
        if self.confidence is not None or self.pose_features or cfg.hypotheses_per_detection > 1:
            self._lap("confidence", t0)
        if (cfg.depth_proposals or cfg.instance_classes > 1) and self.model_points is not None:
            out = one_per_object(out, dict(zip(self.obj_ids, self.diameters, strict=True)), duplicate_score)
        return out

    def _propose(self, rgb, depth_m, K, instances, cfg: PipelineConfig, check) -> list[Instance]:
        """The propose stage: the segmentation's instances (unless given), each group cut to its surest member.

        Instances of one group (``Instance.group``: a depth segment posed as several classes;
        depth_segments.named_segments) are first posed with a quick verification (at most 3 anchors, no
        twins, no polish); only each group's surest member goes on to the full one."""
        if instances is None:
            instances = self.segment(rgb, depth_m, K)
            check()
        t0 = time.perf_counter()
        quick = any(i.group >= 0 for i in instances)
        if quick:
            instances = self._surest_classes(rgb, depth_m, K, instances, cfg, check)
        for stage in ("crops", "pose_net", "voting", "refine", "confidence", "proposal_classes"):
            self.last_timings.pop(stage, None)
        if quick:
            self._lap("proposal_classes", t0)
        return instances

    def _verify(self, crops, pred, votes, depth_m, K, cfg: PipelineConfig, priors, prior_gate: float) -> Verified:
        """The verify stage's inputs from the objects' model data (points, normals, symmetries, priors)."""
        if not cfg.refines:
            return verify(
                crops.batch.points, pred, votes.center, votes.degenerate, None, None, None, None, depth_m, K, cfg
            )
        rows = [i.class_id - 1 for i in crops.instances]
        sym = None if self._symmetry is None else tuple(x[rows] for x in self._symmetry)
        model, normals = self._model_batch(rows, cfg.refine_model_points, normals=cfg.icp_mode == "plane")
        prior = self._priors(rows, votes.center, priors or [], prior_gate)
        return verify(
            crops.batch.points, pred, votes.center, votes.degenerate, model, normals, sym, prior, depth_m, K, cfg
        )

    def _surest_classes(self, rgb, depth_m, K, instances: list[Instance], cfg: PipelineConfig, check) -> list:
        """``instances`` with each group cut to its member whose quick pose is the most confident."""
        grouped = [i for i in instances if i.group >= 0]
        quick = replace(
            cfg,
            verify_top_k=min(cfg.verify_top_k, 3),
            twin_steps=0,
            polish_iters=0,
            depth_proposals=False,
            instance_classes=1,
        )
        # posed as plain instances (no group): the quick pass is one estimate, not another round of this
        dets, _ = self.estimate(rgb, depth_m, K, [i._replace(group=-1) for i in grouped], check, config=quick)
        group_of = {(i.box, i.class_id): i.group for i in grouped}
        dets = surest_of_groups(dets, [group_of[(d.box, d.class_idx + 1)] for d in dets], duplicate_score)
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
        cfg = cfg or TrackConfig()
        if not tracks:
            return []
        t0 = time.perf_counter()
        rows = [d.class_idx for d in tracks]
        objects = [self._tracking_object(r, cfg.model_points) for r in rows]
        model, normals, spacing = ([o[k] for o in objects] for k in range(3))
        grids = self.tracking_grids(rows, cfg)
        starts = [(d.R_m2c, d.t_m2c) if motion is None else motion.predict(d.R_m2c, d.t_m2c) for d in tracks]
        stages: dict[str, float] = {}
        steps = track_step(depth_m, K, model, normals, starts, cfg, np.array(spacing), grids, stages)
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
            out.append(self.scorer.with_covariance(moved) if self.scorer is not None else moved)
        self.last_timings = {"track": time.perf_counter() - t0, **{f"track_{k}": v for k, v in stages.items()}}
        return out

    def _tracking_object(self, row: int, m: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Object ``row``'s m model points and normals (M x 3, float64 numpy: tracker.py runs on the CPU) and
        their point spacing [m], kept after the first call."""
        if (row, m) not in self._track_cache:
            pts, nrm = (x[0].double().cpu().numpy() for x in self._model_batch([row], m, normals=True))
            self._track_cache[row, m] = (pts, nrm, float(point_spacing(pts[None])[0]))
        return self._track_cache[row, m]

    def tracking_grids(self, rows: list[int] | None = None, cfg=None) -> list:
        """The nearest-point lookups (nearest.NearestGrid) of objects ``rows`` (default: all) for tracking
        with ``cfg``, built on first use and kept (0.2-0.7 s an object on a CPU: a caller that must not
        stall its first tracked frame calls this up front)."""
        cfg = cfg or TrackConfig()
        rows = list(range(len(self.obj_ids))) if rows is None else rows
        pad = grid_pad(cfg)
        out = []
        for r in rows:
            key = (r, cfg.model_points, pad)
            if key not in self._grid_cache:
                self._grid_cache[key] = NearestGrid(self._tracking_object(r, cfg.model_points)[0], pad)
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

    @property
    def confidence(self):
        """The checkpoint's ConfidenceModel (model/inference/confidence.py), or None."""
        return self.scorer.confidence if self.scorer is not None else None

    @property
    def covariance(self):
        """The checkpoint's CovarianceModel (model/inference/uncertainty.py), or None."""
        return self.scorer.covariance if self.scorer is not None else None

    def symmetry_of(self, row: int) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Object ``row``'s discrete symmetry rotations (3 x 3, identity left out) and continuous axis (or None)."""
        return self._symmetries[row] if self._symmetries else ([], None)
