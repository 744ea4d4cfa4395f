"""Scores of a pose stream against ground truth, frame after frame: what a consumer of ``~/<object>/pose``
sees over a sequence (jitter, flips to a symmetric equivalent, other sudden turns, id changes, ADD(-S)).

The caller feeds each frame's followed poses (one per object name) with the frame's ground truth, and
optionally every published instance (``~/<object>/poses``, ``~/detections``): then each ground-truth
instance is scored too (how many frames it had a right pose; how often the id of that pose changed).
:meth:`SequenceScore.summary` gives the figures. Used by the tracking benchmark (rgbd_pose/bench/).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.inference.symmetry import nearest_equivalent

from .metrics import add_s, re

TURN_DEG = 30.0  # a frame-to-frame turn above this is a flip or a switch
SAME_DEG = 15.0  # a turn whose nearest symmetric equivalent of the last pose is within this: a flip
STEADY = 0.9  # a ground-truth instance with a right pose on at least this fraction of the frames is steady


@dataclass
class FollowedPose:
    """One published ``~/<object>/pose`` of a frame: the object's name, instance id and pose (model to camera)."""

    name: str
    instance_id: int
    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray


@dataclass
class SequenceScore:
    """Accumulates a stream's followed poses. ``objects``: obj_id -> ObjectInfo (model_points, diameter,
    symmetric); ``symmetry_of``: obj_id -> (discrete rotations, continuous axis), as
    nearest_equivalent takes them; ``threshold``: ADD(-S) right below this fraction of the diameter."""

    objects: dict
    symmetry_of: object
    threshold: float = 0.1
    frames: int = 0
    jitter_mm: list = field(default_factory=list)
    jitter_deg: list = field(default_factory=list)
    # the frame-to-frame change of each followed pose's error against its ground truth (in mm and degrees): the
    # jitter a moving camera's stream shows, its own motion taken out (on a still one, the jitter above)
    error_jitter_mm: list = field(default_factory=list)
    error_jitter_deg: list = field(default_factory=list)
    flips: int = 0
    switches: int = 0
    id_changes: int = 0
    right: int = 0
    scored: int = 0
    recall: dict = field(default_factory=dict)  # obj_id -> frames its followed pose was right
    in_view: set = field(default_factory=set)
    instance_right: dict = field(default_factory=dict)  # ground-truth instance index -> frames with a right pose
    instance_id_changes: int = 0  # a ground-truth instance's right pose came with another id than the last one
    scored_instances: bool = False
    _last: dict = field(default_factory=dict)  # name -> (R, t, instance id)
    _last_error: dict = field(default_factory=dict)  # name -> (rotation error, translation error, instance id)
    _last_instance_id: dict = field(default_factory=dict)  # ground-truth instance index -> id of its right pose

    def _error(self, p: FollowedPose, gt) -> float:
        """ADD(-S) of ``p`` against ``gt`` as a fraction of the object's diameter."""
        o = self.objects[p.obj_id]
        err = add_s(p.R_m2c, p.t_m2c, gt.R_m2c, gt.t_m2c, o.model_points.numpy(), bool(o.symmetric))
        return err / o.diameter

    def add_frame(self, poses: list[FollowedPose], gts: list, instances: list[FollowedPose] | None = None) -> None:
        """A frame's followed poses, its ground truth (objects with obj_id, R_m2c, t_m2c, in the same order on
        every frame of a scene) and, optionally, every instance published on the frame."""
        self.frames += 1
        if instances is not None:
            self.scored_instances = True
            for k, g in enumerate(gts):
                if g.obj_id not in self.objects:
                    continue
                errors = [(self._error(p, g), p.instance_id) for p in instances if p.obj_id == g.obj_id]
                err, iid = min(errors, key=lambda e: e[0]) if errors else (float("inf"), None)
                right = err < self.threshold
                self.instance_right[k] = self.instance_right.get(k, 0) + int(right)
                if right:
                    self.instance_id_changes += k in self._last_instance_id and self._last_instance_id[k] != iid
                    self._last_instance_id[k] = iid
        self.in_view.update(g.obj_id for g in gts if g.obj_id in self.objects)
        for p in poses:
            if p.name in self._last:
                R_prev, t_prev, i0 = self._last[p.name]
                self.jitter_mm.append(1000 * float(np.linalg.norm(p.t_m2c - t_prev)))
                self.jitter_deg.append(re(p.R_m2c, R_prev))
                if self.jitter_deg[-1] > TURN_DEG:
                    same = re(nearest_equivalent(p.R_m2c, R_prev, *self.symmetry_of(p.obj_id)), R_prev)
                    self.flips += same < SAME_DEG
                    self.switches += same >= SAME_DEG
                self.id_changes += p.instance_id != i0
            self._last[p.name] = (p.R_m2c, p.t_m2c, p.instance_id)
            cands = [g for g in gts if g.obj_id == p.obj_id]
            if not cands:
                continue
            gt = min(cands, key=lambda g: np.linalg.norm(g.t_m2c - p.t_m2c))
            E, e = gt.R_m2c.T @ p.R_m2c, p.t_m2c - gt.t_m2c  # the error, in the model frame and the camera's
            last = self._last_error.get(p.name)
            if last is not None and last[2] == p.instance_id:
                self.error_jitter_mm.append(1000 * float(np.linalg.norm(e - last[1])))
                self.error_jitter_deg.append(re(E, last[0]))
            self._last_error[p.name] = (E, e, p.instance_id)
            ok = self._error(p, gt) < self.threshold
            self.right += ok
            self.scored += 1
            self.recall[p.obj_id] = self.recall.get(p.obj_id, 0) + int(ok)

    def summary(self) -> dict:
        nan = float("nan")
        ids = sorted(self.in_view)
        return {
            "jitter_mm_p50": float(np.median(self.jitter_mm)) if self.jitter_mm else nan,
            "jitter_deg_p50": float(np.median(self.jitter_deg)) if self.jitter_deg else nan,
            "error_jitter_mm_p50": float(np.median(self.error_jitter_mm)) if self.error_jitter_mm else nan,
            "error_jitter_deg_p50": float(np.median(self.error_jitter_deg)) if self.error_jitter_deg else nan,
            "flips": int(self.flips),
            "pose_switches": int(self.switches),
            "id_changes": int(self.id_changes),
            "followed_poses": self.scored,
            "add_s_right_fraction": self.right / self.scored if self.scored else nan,
            # BOP-style: per object of the scene, the fraction of frames whose pose was right (none published: wrong)
            "add_s_recall_mean": float(np.mean([self.recall.get(i, 0) / self.frames for i in ids])) if ids else nan,
        } | (self._instance_summary() if self.scored_instances else {})

    def _instance_summary(self) -> dict:
        right = [n / self.frames for n in self.instance_right.values()]
        return {
            "instances_in_view": len(right),
            "instances_steady": sum(r >= STEADY for r in right),  # a right pose on >= STEADY of the frames
            "instance_recall_min": min(right) if right else float("nan"),
            "instance_id_changes": int(self.instance_id_changes),
        }
