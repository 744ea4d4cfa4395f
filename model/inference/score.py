"""The scoring stage: the verified poses as Detections, each with its covariance (the checkpoint's
CovarianceModel), its confidence (the ConfidenceModel) and its next-best distinct poses."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from .confidence import pose_features
from .config import ALTERNATIVE_MIN_ANGLE_DEG
from .results import Detection, Hypothesis
from .symmetry import equivalent_angle
from .uncertainty import covariance_features


def detections(crops, pred, votes, verified, obj_ids: list[int]) -> list[Detection]:
    """One Detection per cropped instance (crops.CropBatch), from the network's prediction, the votes
    (vote.Votes) and the verified poses (refine.Verified)."""
    out = []
    info = verified.info
    for i, (inst, inp) in enumerate(zip(crops.instances, crops.inputs, strict=True)):
        a = int(verified.anchor[i])
        out.append(
            Detection(
                obj_id=obj_ids[inst.class_id - 1],
                class_idx=inst.class_id - 1,
                R_m2c=verified.R[i].double().cpu().numpy(),
                t_m2c=verified.t[i].double().cpu().numpy(),
                sigma=float(pred.sigma[i, a]),
                sigma_all=pred.sigma[i].cpu().numpy(),
                anchor=a,
                inlier_ratio=float(votes.inlier_ratio[i]),
                inlier_count=int(votes.inlier_count[i]),
                valid_points=inp.n_valid,
                degenerate=bool(votes.degenerate[i]),
                box=inst.box,
                seg_score=inst.score,
                fit_residual_m=float(verified.residual[i]),
                from_twin=bool(info["from_twin"][i]) if "from_twin" in info else False,
                from_prior=bool(info["from_prior"][i]) if "from_prior" in info else False,
                vote_spread_m=float(votes.spread[i]),
            )
        )
    return out


class Scorer:
    """What scoring needs per pose-net row: model points [m], diameters [m], symmetries (discrete 3 x 3
    rotations, continuous axis or None), and the checkpoint's confidence and covariance models (or None)."""

    def __init__(self, model_points, diameters, symmetries, confidence=None, covariance=None):
        self.model_points = [np.asarray(m, dtype=np.float64) for m in model_points]
        self.diameters, self.symmetries = list(diameters), list(symmetries)
        self.confidence, self.covariance = confidence, covariance

    def symmetry_of(self, row: int) -> tuple[list[np.ndarray], np.ndarray | None]:
        return self.symmetries[row] if self.symmetries else ([], None)

    def with_covariance(self, d: Detection) -> Detection:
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

    def with_confidence(self, d: Detection, mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Detection:
        r = d.class_idx
        feats = pose_features(
            d.R_m2c,
            d.t_m2c,
            mask,
            depth_m,
            K,
            self.model_points[r],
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

    def with_alternatives(self, d: Detection, i: int, cands, mask, depth_m, K, n: int) -> Detection:
        """``d`` with up to ``n`` next-best verified hypotheses (``cands``: verify_and_refine's candidates of
        instance ``i``) that turn at least ALTERNATIVE_MIN_ANGLE_DEG from every kept pose and its symmetries."""
        R_c, t_c, score, _, fit = (x[i] for x in cands)
        kept, alts = [d.R_m2c], []
        sym = self.symmetry_of(d.class_idx)
        for j in torch.argsort(score).tolist():
            if len(alts) == n or not torch.isfinite(score[j]):
                break
            R = R_c[j].double().numpy()
            if min(equivalent_angle(K0, R, *sym) for K0 in kept) < ALTERNATIVE_MIN_ANGLE_DEG:
                continue
            t = t_c[j].double().numpy()
            conf = float("nan")
            if self.confidence is not None:
                alt = replace(d, R_m2c=R, t_m2c=t, fit_residual_m=float(fit[j]))
                conf = self.with_confidence(alt, mask, depth_m, K).confidence
            kept.append(R)
            alts.append(Hypothesis(R, t, conf))
        alts.sort(key=lambda h: -h.confidence if np.isfinite(h.confidence) else 0.0)
        return replace(d, alternatives=tuple(alts))

    def __call__(self, dets, crops, verified, depth_m, K, cfg, features: bool) -> list[Detection]:
        """``dets`` (``detections``'s) with covariance, confidence (also when ``features``: evaluate's
        pose features without a confidence model) and alternatives (``cfg.hypotheses_per_detection``)."""
        dets = [self.with_covariance(d) for d in dets]
        masks = [inst.mask for inst in crops.instances]
        if self.confidence is not None or features:
            dets = [self.with_confidence(d, m, depth_m, K) for d, m in zip(dets, masks, strict=True)]
        if cfg.hypotheses_per_detection > 1 and "candidates" in verified.info:
            cands = [x.cpu() for x in verified.info["candidates"]]
            n = cfg.hypotheses_per_detection - 1
            dets = [
                self.with_alternatives(d, i, cands, m, depth_m, K, n)
                for i, (d, m) in enumerate(zip(dets, masks, strict=True))
            ]
        return dets
