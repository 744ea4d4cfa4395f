"""A camera stream's state from frame to frame, without ROS: what pose_node, replay, the bench and
``rgbd-pose evaluate --param mode=track`` share.

``FrameSequence`` holds the published instances' tracks, their common motion, the re-detection
schedule and the instance ids (instances.py), and turns one frame (arrays, a stamp) into the
selected detections per object (``select``: the publish policy). With ``mode`` track, a frame after
a detection follows the tracks on the new depth (``PosePipeline.track``: ICP from their last poses
moved by the common motion, no networks) instead of detecting again. The whole pipeline runs on
the first frame, when a track is lost (on that same frame, so none is skipped), after a reset,
when the stamps go back, and when ``redetect_period_s`` has passed since the frame after the last
detection (``redetect_unpublished_period_s`` when that detection left an instance of a published
object below the thresholds: nothing follows it, and a view a little later may pose it), unless
nothing changed since that frame (scene_change.Reference: the held tracks and the depth outside
them; ``redetection_due``): then it waits for ``redetect_still_period_s`` (but for the first
``redetect_unpublished_tries`` detections in a row that leave an instance unpublished: another image's
noise may pose it). A re-detection
poses the instances that no track explains (``explained``; with ``redetect_untracked_only``, else every
one) with the tracks' poses as priors in its verification; the tracks it explains go on as they are.
``instances.merge`` decides per detection: the track keeps its pose where its own fitted best or the two
agree, is corrected where the detection fitted better, goes on as it was where the detection falls below the
publish thresholds, and a new instance starts from the canonical symmetric equivalent (symmetry.py). A
detector beside the frame path (pose_node/background.py) uses the same pieces: ``Request``/``detect``,
``merge_detections``, ``finish``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .checkpoint import CheckpointObject
from .confidence import project
from .config import PipelineConfig
from .instances import InstanceIds, box_iou, merge
from .publish import PublishThresholds
from .results import most_confident_first
from .scene_change import Reference
from .tracker import CommonMotion, TrackConfig, box_corners

MODES = ("track", "detect")  # the first: pose_node's default


@dataclass
class ObjectResult:
    """One object of the published set in one frame."""

    obj: CheckpointObject  # name, obj_id, model points, mesh, ...
    detections: list  # every instance estimated, most confident first (most_confident_first)
    selected: list  # those that pass the thresholds (what the node publishes), in that order
    rejected: str | None = None  # when none passes: why the first of them did not (for /diagnostics)
    ids: list[int] = field(default_factory=list)  # the selected instances' ids (instances.InstanceIds)
    followed: int | None = None  # index in ``selected`` of the instance ~/<object>/pose publishes

    @property
    def pose(self):
        """The detection ~/<object>/pose publishes: the followed instance, else the most confident; or None."""
        if not self.selected:
            return None
        return self.selected[self.followed if self.followed is not None else 0]

    @property
    def name(self) -> str:
        return self.obj.name

    @property
    def obj_id(self) -> int:
        return self.obj.obj_id


def select(
    detections, objects: list[CheckpointObject], class_of_name: dict[str, int], limits: PublishThresholds
) -> list[ObjectResult]:
    """Per published object: its detections, most confident first (lowest sigma without a confidence
    model), and those that pass ``limits`` (``PublishThresholds.reason``: thresholds and not degenerate).

    ``class_of_name``: each object's segmentation class (pose-net row + 1).
    """
    by_class: dict[int, list] = {}
    for d in detections:
        by_class.setdefault(d.class_idx + 1, []).append(d)
    out = []
    for o in objects:
        dets = most_confident_first(by_class.get(class_of_name[o.name], []))
        why = [limits.reason(d) for d in dets]
        ok = [d for d, w in zip(dets, why, strict=True) if w is None]
        out.append(ObjectResult(o, dets, ok, why[0] if dets and not ok else None))
    return out


@dataclass
class Request:
    """One frame to detect (``detect``): what a detection needs besides the pipeline."""

    rgb: object
    depth_m: object
    K: object
    config: object  # the PipelineConfig now (parameters may change while the node runs)
    classes: set  # the segmentation classes to keep (the published objects)
    max_instances: int
    priors: list  # Detections: the tracks held on this frame
    prior_gate: float
    untracked_only: bool = False  # pose only the instances that no prior explains (explained)


def detect(pipeline, req: Request, check: Callable[[], None] | None = None, instances=None) -> tuple[list, list]:
    """A detection, on the frame path, a detector's thread or a child process: segmentation of ``req``'s frame
    (unless ``instances`` are given: an external label image's), the instances of its classes (at most
    ``max_instances``), and their poses with the tracks as priors; ``check`` as for PosePipeline.estimate."""
    check = check or (lambda: None)
    if instances is None:
        instances = pipeline.segment(req.rgb, req.depth_m, req.K)
        check()
    instances = [i for i in instances if i.class_id in req.classes][: req.max_instances]
    held = []
    if req.untracked_only and req.priors and pipeline.model_points is not None:
        instances, held = explained(instances, req.priors, pipeline.model_points, req.K)
    detections, skipped = pipeline.estimate(
        req.rgb, req.depth_m, req.K, instances=instances, check=check, priors=req.priors, prior_gate=req.prior_gate
    )
    return [*detections, *held], skipped


EXPLAINED_IOU = 0.5  # an instance whose box overlaps a track's projected box of its object this much: explained


def projected_box(model_points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple:
    """The image box (x0, y0, x1, y1) of model points (M x 3) posed at (R, t), through K."""
    uv = project(model_points @ np.asarray(R).T + np.asarray(t), K)
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()) + 1, float(uv[:, 1].max()) + 1


def explained(instances: list, priors: list, model_points, K) -> tuple[list, list]:
    """The instances that no prior (a track held on the frame) explains, and the priors that explain one, marked
    ``from_prior``. A prior explains the instance of its object whose box overlaps its projected box most, at
    least EXPLAINED_IOU; each explains one. A region posed as several classes (``Instance.group``) goes with
    its explained member. The re-detection then poses what is new, and the tracks it explains go on as they
    are (they are checked against the depth on every frame)."""
    K = np.asarray(K, dtype=np.float64)
    boxes = [projected_box(model_points[d.class_idx].numpy(), d.R_m2c, d.t_m2c, K) for d in priors]
    pairs = sorted(
        (
            (box_iou(inst.box, boxes[j]), k, j)
            for k, inst in enumerate(instances)
            for j, d in enumerate(priors)
            if inst.class_id == d.class_idx + 1
        ),
        reverse=True,
    )
    used_inst, used_prior = set(), set()
    for iou, k, j in pairs:
        if iou < EXPLAINED_IOU:
            break
        if k in used_inst or j in used_prior:
            continue
        used_inst.add(k)
        used_prior.add(j)
    groups = {instances[k].group for k in used_inst if instances[k].group >= 0}
    kept = [inst for k, inst in enumerate(instances) if k not in used_inst and inst.group not in groups]
    return kept, [replace(priors[j], from_prior=True) for j in sorted(used_prior)]


@dataclass(frozen=True)
class SequenceSettings:
    """The stream settings (pose_node's parameters of the same names; pose_node/params.sequence_settings)."""

    mode: str = "track"
    redetect_period_s: float = 2.0
    id_gate: float = 0.5
    id_grace_s: float = 1.0
    max_instances: int = 20
    redetect_untracked_only: bool = True
    redetect_still_period_s: float = 10.0
    redetect_unpublished_period_s: float = 0.5
    redetect_unpublished_tries: int = 3
    track: TrackConfig = field(default_factory=TrackConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    publish: PublishThresholds = field(default_factory=PublishThresholds)


@dataclass
class Step:
    """What one frame gave: the selected detections per object, and how they were made."""

    objects: list[ObjectResult]
    skipped: list  # results.Skipped
    n_detections: int
    tracked: bool  # followed from the last frame's poses, not detected
    lost: list[str] = field(default_factory=list)  # why tracks were lost on this frame


class FrameSequence:
    """The tracks, motion, re-detection schedule and instance ids of one camera stream (module docstring)."""

    def __init__(self, pipeline, published: list[CheckpointObject]):
        self.pipeline = pipeline
        self.published = list(published)
        self.class_of_name = {o.name: i + 1 for i, o in enumerate(pipeline.objects)}
        self.wanted_classes = {self.class_of_name[o.name] for o in self.published}
        self.ids = InstanceIds()
        self.tracks: list = []  # mode track: the last frame's published detections, followed on the next
        self.track_keys: list[tuple[str, int]] = []  # (object, instance id) of each of self.tracks
        self.detected_s: float | None = None  # stamp of the last full detection
        # the re-detection period counts from the first frame after a detection on the frame path (a detection
        # that takes longer than the period leaves the stream a period of tracked frames all the same)
        self.since_s: float | None = None
        self.requested_s: float | None = None  # stamp of the last frame handed to a background detector
        self.want_detection = False  # a track was lost since then
        self.motion = CommonMotion()  # the tracks' common motion, predicted for the next frame
        self._corners = [box_corners(m.numpy()) for m in pipeline.model_points or []]  # per object
        self.lost_tracks: list = []  # the last poses of tracks lost lately (a re-found one keeps its equivalent)
        # the scene at the start of the period (scene_change): while it did not change, a re-detection waits for
        # redetect_still_period_s; checked_s: the last time it was compared
        self.reference: Reference | None = None
        self.checked_s: float | None = None
        self.deferred = 0  # re-detections deferred so far: nothing had changed
        self.last_change: str | None = None  # what the last comparison with the reference found changed
        # how many detections in a row left an instance of a published object below the thresholds (no track
        # follows it: ``unpublished``); the first redetect_unpublished_tries are retried whatever the still gate
        self.unpublished_runs = 0

    def reset(self) -> None:
        """Forget every track: the next frame is detected."""
        self.tracks, self.track_keys, self.detected_s, self.lost_tracks = [], [], None, []
        self.since_s = self.reference = None
        self.unpublished_runs = 0

    @property
    def unpublished(self) -> bool:
        """The last detection left an instance of a published object below the thresholds: the next
        re-detection is due after redetect_unpublished_period_s."""
        return self.unpublished_runs > 0

    def redetection_due(self, clock_s: float, stamp_s: float, depth_m, K, tracks: list, s: SequenceSettings) -> bool:
        """Whether a re-detection is due on this frame, ``clock_s`` the start of the period: redetect_period_s
        has passed, and the scene changed since the reference (scene_change.Reference, of the period's first
        frame or, beside a background detector, of the frame that merged its result: the held tracks, the depth
        outside them; compared once a period) or redetect_still_period_s has passed too.
        Without a depth (``depth_m`` None) or with redetect_still_period_s <= redetect_period_s, the period
        alone. ``tracks``: the Detections held on this frame."""
        period = self.period(s)
        gate = depth_m is not None and bool(self._corners) and s.redetect_still_period_s > period
        if gate and self.reference is None:
            self.reference, self.checked_s, self.last_change = Reference.capture(depth_m, tracks), stamp_s, None
        if stamp_s - clock_s < period:
            return False
        if not gate or stamp_s - clock_s >= s.redetect_still_period_s:
            return True
        if self.unpublished and self.unpublished_runs <= s.redetect_unpublished_tries:
            return True  # another image of a still view may pose it: its noise differs (retried a few times)
        if stamp_s - self.checked_s < period:
            return self.last_change is not None  # compared less than a period ago: as then
        K = np.asarray(K, dtype=np.float64)
        points = self.pipeline.model_points
        boxes = [projected_box(points[d.class_idx].numpy(), d.R_m2c, d.t_m2c, K) for d in tracks]
        self.checked_s = stamp_s
        self.last_change = self.reference.changed(depth_m, tracks, boxes, self.pipeline.symmetry_of)
        if self.last_change is None:
            self.deferred += 1
        return self.last_change is not None

    def period(self, s: SequenceSettings) -> float:
        """The re-detection period now: redetect_unpublished_period_s while the last detection left an instance
        unpublished (``unpublished``), else redetect_period_s."""
        return min(s.redetect_period_s, s.redetect_unpublished_period_s) if self.unpublished else s.redetect_period_s

    def can_track(self, stamp_s: float, external_mask: bool, s: SequenceSettings) -> bool:
        """Whether this frame's tracks are followed: mode track, tracks to follow, stamps that did not go back
        (a replay, a restart: detect)."""
        if s.mode != "track" or external_mask or not self.tracks or self.detected_s is None:
            return False
        return stamp_s >= self.detected_s

    def follow(self, depth_m, K, s: SequenceSettings) -> tuple[list, list[str]]:
        """The tracks followed onto this frame's depth: (held (key, Detection) pairs, why the others were lost);
        the common motion updated."""
        followed = self.pipeline.track(depth_m, K, self.tracks, s.track, self.motion)
        held, lost, before = [], [], []
        for d, key, x in zip(self.tracks, self.track_keys, followed, strict=True):
            if isinstance(x, str):
                lost.append(f"{self.pipeline.objects[d.class_idx].name}: {x}")
                self.lost_tracks = [*self.lost_tracks[-15:], d]
            else:
                held.append((key, x))
                before.append(d)
        self.motion.update(
            [(d.R_m2c, d.t_m2c) for d in before],
            [(x.R_m2c, x.t_m2c) for _, x in held],
            [self._corners[d.class_idx] for d in before],
        )
        self.want_detection |= bool(lost)
        return held, lost

    def request(self, rgb, depth_m, K, held, s: SequenceSettings) -> Request:
        """A detection of this frame with these settings, the held tracks ((key, Detection) pairs) as priors."""
        priors = [x for _, x in held]
        return Request(
            rgb, depth_m, K, s.pipeline, set(self.wanted_classes), s.max_instances, priors, s.id_gate,
            s.redetect_untracked_only,
        )  # fmt: skip

    def merge_detections(self, detections: list, then: list, now: list, s: SequenceSettings) -> list:
        """instances.merge with this stream's objects, id_gate, lately lost tracks and publish thresholds."""
        p = self.pipeline
        return merge(detections, then, now, p.diameters, p.symmetry_of, s.id_gate, self.lost_tracks, s.publish.accepts)

    def finish(self, detections, stamp_s: float, s: SequenceSettings, tracked: bool = False) -> list[ObjectResult]:
        """Thresholds, instance ids and (mode track) the tracks of the next frame; ``tracked``: ``detections`` are
        the tracks followed onto this frame, not a detection's."""
        objects = select(detections, self.published, self.class_of_name, s.publish)
        for r in objects:
            gate = s.id_gate * r.obj.diameter
            centres, boxes = [d.t_m2c for d in r.selected], [d.box for d in r.selected]
            r.ids = self.ids.assign(r.name, centres, stamp_s, gate, s.id_grace_s, boxes)
            r.followed = self.ids.follow(r.name, r.ids)
        track = s.mode == "track"
        if track and not tracked:
            left = any(len(r.selected) < len(r.detections) for r in objects)
            self.unpublished_runs = self.unpublished_runs + 1 if left else 0
        self.tracks = [d for r in objects for d in r.selected] if track else []
        self.track_keys = [(r.name, i) for r in objects for i in r.ids] if track else []
        return objects

    def tracked_step(self, held, lost, stamp_s: float, s: SequenceSettings, depth_m=None, K=None) -> Step | None:
        """The frame as tracked when no detection is due (tracks held, none lost, no re-detection due:
        ``redetection_due``, given the frame's depth and intrinsics); None when it must be detected."""
        if self.since_s is None:
            self.since_s, self.reference = stamp_s, None
        tracks = [x for _, x in held]
        if held and not lost and not self.redetection_due(self.since_s, stamp_s, depth_m, K, tracks, s):
            return Step(self.finish(tracks, stamp_s, s, tracked=True), [], len(held), True, lost)
        return None

    def detected_step(
        self, rgb, depth_m, K, stamp_s: float, held, lost, s: SequenceSettings, instances=None, check=None
    ) -> Step:
        """The whole pipeline on this frame (the held tracks as priors), merged into the tracks in mode track."""
        if not held:  # nothing followed onto this frame: no motion to go on from
            self.motion.reset()
        detections, skipped = detect(self.pipeline, self.request(rgb, depth_m, K, held, s), check, instances)
        if s.mode == "track":
            detections = self.merge_detections(detections, held, held, s)
            self.detected_s = self.requested_s = stamp_s
            self.since_s = self.reference = None
            self.want_detection = False
        return Step(self.finish(detections, stamp_s, s), skipped, len(detections), False, lost)

    def step(self, rgb, depth_m, K, stamp_s: float, s: SequenceSettings, instances=None, check=None) -> Step:
        """One frame of the stream, detected or tracked as the settings and the state say."""
        held, lost = [], []
        if self.can_track(stamp_s, instances is not None, s):
            held, lost = self.follow(depth_m, K, s)
            tracked = self.tracked_step(held, lost, stamp_s, s, depth_m, K)
            if tracked is not None:
                return tracked
            if check is not None:
                check()
        return self.detected_step(rgb, depth_m, K, stamp_s, held, lost, s, instances, check)
