"""The settings of the frame path: ``PipelineConfig`` (what the pipeline does per frame; pose_node's
parameters set it) and ``InferenceOptions`` (how the networks run, fixed for a pipeline's life)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .refine import RefineConfig

ICP_MODES = ("plane", "point")


@dataclass(frozen=True)
class PipelineConfig:
    """Every setting of the frame path; the defaults are what pose_node ships (pose_node/params.py reads them).

    :meth:`paper` is the paper's pose stage: the lowest-sigma anchor, no verification, ICP or gates.
    """

    min_area: int = 100  # segmentation regions below this are dropped [px]
    seg_min_conf: float = 0.35  # a class is an object of its region when this sure (model/inference/segnet.py)
    min_points: int = 30  # instances with fewer mask & depth pixels are skipped
    vote_hyps_per_round: int = 128  # RANSAC (voting_cuda.ransac_vote)
    vote_max_rounds: int = 20
    vote_inlier_threshold: float = 0.99
    seed: int = 0  # voting generator seed: the same frame gives the same poses
    # depth-based verification of the top-k anchors and ICP (model/inference/refine.py; 0 = the paper's choice)
    verify_top_k: int = 10
    icp_iters: int = 5
    refine_trunc: float = 0.02  # [m] correspondences farther than this are ignored
    refine_model_points: int = 384  # ICP and the verification's score (docs/refine.md, "Model points")
    # verification: + weight x refine_trunc x the fraction of model points the pose puts in front of the
    # observed depth (more than free_space_tol) — surface where the camera saw through (0 = off)
    free_space_weight: float = 1.0
    free_space_tol: float = 0.01  # [m]
    free_space_margin_px: int = 4  # the test reads the nearest depth within this many pixels (refine.py)
    # verification: + weight x refine_trunc x the fraction of model points more than support_tol under the
    # support plane (the depth's dominant plane), for an instance standing on it (refine.py; 0 = off)
    support_weight: float = 1.0
    support_tol: float = 0.01  # [m]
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
    max_working_pixels: int = 1280 * 960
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
    # a segmentation instance scored under instance_classes_below is also posed as its next most probable
    # objects (instance_classes in all, by mean probability over its mask), and the surest pose kept
    instance_classes: int = 1
    instance_classes_below: float = 1.0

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
            support_weight=0.0,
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
            support_weight=self.support_weight,
            support_tol=self.support_tol,
        )

    @property
    def refines(self) -> bool:
        """Verification or ICP runs (both need the objects' model points)."""
        return self.verify_top_k > 0 or self.icp_iters > 0


ALTERNATIVE_MIN_ANGLE_DEG = 20.0  # a next-best pose must turn at least this far from every kept one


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
