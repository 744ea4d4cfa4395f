"""One frame, messages in, selected detections out: the part of pose_node that replay shares.

``FrameProcessor`` loads a checkpoint the way the node's configure does and turns one
synchronised (rgb, depth, CameraInfo[, label mask]) set into detections, applying the
node's thresholds. The node publishes its result; ``rgbd-pose replay-eval`` in its
in-process mode calls it directly on messages read from a bag, so both paths run the
same code and (voting is seeded per frame) give the same poses for the same frame.

With ``mode`` track, a frame after a detection follows the published instances on the new depth
(``PosePipeline.track``: ICP from their last poses, no networks) instead of detecting again. The
whole pipeline runs on the first frame, when a track is lost (on that same frame, so none is
skipped), after ``reset``, and when ``redetect_period_s`` has passed since the last detection (to
find new objects). A detection that continues a track held on that frame keeps the track's pose (and
the detection's scores), one that continues a lost track takes the symmetric equivalent nearest its
last pose, and a new one starts from the canonical equivalent (model/inference/tracker.py).

No rclpy here: parameters come through a getter (the node's ``get_parameter``, or the
defaults of pose_node/params.py with overrides).
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from model.inference.checkpoint import CheckpointObject
from model.inference.crops import working_frame
from model.inference.pipeline import PublishThresholds, most_confident_first
from msg_adapters import decode_rgbd_frame, image_to_numpy, stamp_to_ns

from .params import inference_options, pipeline_config, publish_thresholds, track_config
from .tracking import InstanceIds

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


class InputProblem(Exception):
    """A frame the node cannot use: ``cause`` is a short stable key, ``level`` WARN or ERROR."""

    def __init__(self, cause: str, message: str, level: str = "ERROR"):
        super().__init__(message)
        self.cause, self.level = cause, level


def check_age(age_ms: float, max_age_ms: float) -> None:
    """InputProblem ``frame_too_old`` (WARN) when a frame stamped ``age_ms`` ago is older than the limit (0 = off)."""
    if max_age_ms > 0 and age_ms > max_age_ms:
        raise InputProblem(
            "frame_too_old",
            f"frame stamped {age_ms:.0f} ms ago, older than max_age_ms="
            f"{max_age_ms:g} (a camera clock out of step with this machine's needs "
            "max_age_ms:=0 or time synchronisation)",
            level="WARN",
        )


def parse_object_names(spec: str) -> list[str]:
    """The ``objects`` parameter ("mug, duck") as names; empty = every object of the checkpoint."""
    return [s.strip() for s in str(spec).split(",") if s.strip()]


@dataclass
class ObjectResult:
    """One object of the published set in one frame."""

    obj: CheckpointObject  # name, obj_id, model points, mesh, ...
    detections: list  # every instance estimated, most confident first (most_confident_first)
    selected: list  # those that pass the thresholds (what the node publishes), in that order
    rejected: str | None = None  # when none passes: why the first of them did not (for /diagnostics)
    ids: list[int] = field(default_factory=list)  # the selected instances' ids (tracking.InstanceIds)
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
class Outcome:
    frame: object  # msg_adapters.RGBDFrame
    objects: list[ObjectResult]
    skipped: list  # model.inference.pipeline.Skipped
    n_detections: int
    decode_s: float  # decoding and scaling to the working size
    inference_s: float
    working_scale: float = 1.0  # the working image's size over the input's (model.inference.crops.working_frame)
    tracked: bool = False  # the poses were followed from the last frame's (mode track), not detected
    lost: list[str] = field(default_factory=list)  # why tracks were lost on this frame (it was then detected)


class FrameProcessor:
    """Checkpoint + parameters -> a callable from one message set to an :class:`Outcome`."""

    def __init__(self, get: Callable[[str], object]):
        import torch

        from model.inference.checkpoint import resolve_checkpoint
        from model.inference.confidence import CONFIDENCE_FILE
        from model.inference.pipeline import PosePipeline

        self.get = get
        device = get("device")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        elif device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("device is 'cuda' but torch sees no CUDA device; use device:=cpu or auto")
        torch.set_num_threads(get("torch_threads") or max(1, (os.cpu_count() or 1) - 1))
        ckpt = resolve_checkpoint(get("checkpoint"))
        self.pipeline = PosePipeline.from_checkpoint(ckpt, pipeline_config(get), device, inference_options(get))
        if self.pipeline.seg_net is None and not get("use_external_mask"):
            raise RuntimeError(
                f"{ckpt} has no seg.pt: set use_external_mask:=true and publish labels on "
                f"{get('mask_topic')}, or use a checkpoint with a segmentation network"
            )
        if self.pipeline.confidence is None and get("min_confidence") > 0:
            raise RuntimeError(
                f"min_confidence is {get('min_confidence')} but {ckpt} has no {CONFIDENCE_FILE}: "
                "fit one with rgbd-pose calibrate, or set min_confidence:=0"
            )
        objects = self.pipeline.objects
        for o in objects:
            if not _NAME_RE.match(o.name):
                raise RuntimeError(f"object name {o.name!r} of {ckpt} is not a valid ROS topic token")
        wanted = parse_object_names(get("objects"))
        unknown = sorted(set(wanted) - {o.name for o in objects})
        if unknown:
            raise RuntimeError(f"objects {unknown} are not in {ckpt}; it has {[o.name for o in objects]}")
        self.objects = [o for o in objects if not wanted or o.name in wanted]  # the published ones
        self.class_of_name = {o.name: i + 1 for i, o in enumerate(objects)}
        self.wanted_classes = {self.class_of_name[o.name] for o in self.objects}
        self.ids = InstanceIds()
        self.tracks: list = []  # mode track: the last frame's published detections, followed on the next
        self._detected_s: float | None = None  # stamp of the last full detection
        self._reset_pending = False  # request_reset() from another thread; the next frame resets
        self.device = device
        pose = self.pipeline.pose_net
        n_params = sum(t.numel() for t in pose.parameters()) / 1e6
        self.description = (
            f"{ckpt} (trained by rgbd_pose {self.pipeline.pose_meta.get('code_version', '?')}; "
            f"pose net {n_params:.2f} M parameters, {pose.cfg.n_anchors} anchors, "
            f"{'seg net' if self.pipeline.seg_net is not None else 'external masks'})"
        )

    def reconfigure(self, get) -> None:
        """Pipeline settings from run-time parameters not yet visible through ``self.get`` (on-set callback)."""
        self.pipeline.cfg = pipeline_config(get)

    def check_size(self, name: str, msg) -> None:
        limit = self.get("max_image_pixels")
        if int(msg.width) * int(msg.height) > limit:
            raise InputProblem(
                "image_too_large", f"{name} image {msg.width}x{msg.height} exceeds max_image_pixels={limit}"
            )

    def __call__(self, rgb, depth, info, mask=None, check: Callable[[], None] = lambda: None) -> Outcome:
        """Raises InputProblem or msg_adapters.MessageAdapterError for a frame that cannot be used.

        ``check`` is called between stages; it raises to abandon the frame (the node's shutdown and
        deactivate: model.inference.pipeline.Cancelled).
        """
        get = self.get
        if info is None:
            raise InputProblem("no_camera_info", f"no CameraInfo received on {get('camera_info_topic')} yet")
        self.check_size("rgb", rgb)
        self.check_size("depth", depth)
        t0 = time.perf_counter()
        frame = decode_rgbd_frame(rgb, depth, info, rectified=get("rectified"))
        if not np.any(frame.depth_m > 0):
            raise InputProblem("no_valid_depth", f"depth image ({depth.encoding}) has no valid value")
        # every later stage at a bounded size: a large frame costs what one of max_working_pixels costs
        work = working_frame(frame.rgb, frame.depth_m, frame.camera.K, get("max_working_pixels"))
        t_decode = time.perf_counter() - t0
        check()
        stamp_s = stamp_to_ns(frame.header.stamp) / 1e9
        lost: list[str] = []
        if self._reset_pending:
            self._reset_pending, self.tracks, self._detected_s = False, [], None
        held = []  # the tracks followed on this frame, when it is detected all the same
        if self._can_track(stamp_s, mask is not None):
            followed = self.pipeline.track(work.depth_m, work.K, self.tracks, track_config(get))
            lost = [
                f"{self.pipeline.objects[d.class_idx].name}: {x}"
                for d, x in zip(self.tracks, followed, strict=True)
                if isinstance(x, str)
            ]
            held = [x for x in followed if not isinstance(x, str)]
            if not lost and stamp_s - self._detected_s < get("redetect_period_s"):
                t1 = time.perf_counter()
                objects = self._finish(followed, frame, stamp_s)
                return Outcome(frame, objects, [], len(followed), t_decode, t1 - t0 - t_decode, work.scale, True)
            check()
        instances = None
        if mask is not None:
            self.check_size("mask", mask)
            instances = self._mask_instances(mask, frame.rgb.shape[:2], work.depth_m.shape)
        elif self.pipeline.seg_net is not None:
            instances = self.pipeline.segment(work.rgb, work.depth_m, work.K)
        instances = [i for i in instances if i.class_id in self.wanted_classes][: get("max_instances")]
        detections, skipped = self.pipeline.estimate(work.rgb, work.depth_m, work.K, instances=instances, check=check)
        if get("mode") == "track":
            detections = [self._continue(d, held) for d in detections]
            self._detected_s = stamp_s
        t1 = time.perf_counter()
        objects = self._finish(detections, frame, stamp_s)
        return Outcome(frame, objects, skipped, len(detections), t_decode, t1 - t0 - t_decode, work.scale, False, lost)

    def request_reset(self) -> int:
        """Forget every track before the next frame, which is then detected (``~/reset``, or a change of
        ``mode``); safe from any thread. Returns how many tracks there were."""
        self._reset_pending = True
        return len(self.tracks)

    def _can_track(self, stamp_s: float, external_mask: bool) -> bool:
        """Whether this frame's tracks are followed (and, unless one is lost or redetect_period_s has passed,
        the frame is not detected): mode track, tracks to follow, stamps that did not go back (a replay, a
        restart: detect)."""
        if self.get("mode") != "track" or external_mask or not self.tracks or self._detected_s is None:
            return False
        return stamp_s >= self._detected_s

    def _continue(self, d, held: list):
        """A detection as tracking wants it (module docstring): the pose of the track it continues when that
        track was held on this frame (its object's nearest within id_gate; the detection's scores are kept),
        else the symmetric equivalent nearest the last pose of such a track, else the canonical one."""
        from dataclasses import replace

        from model.inference.tracker import canonical, nearest_equivalent

        gate = self.get("id_gate") * self.pipeline.diameters[d.class_idx]

        def nearest(tracks):
            near = [p for p in tracks if p.class_idx == d.class_idx and np.linalg.norm(p.t_m2c - d.t_m2c) <= gate]
            return min(near, key=lambda p: np.linalg.norm(p.t_m2c - d.t_m2c)) if near else None

        h = nearest(held)
        if h is not None:  # steadier than a fresh detection, and no flip
            return replace(
                d,
                R_m2c=h.R_m2c,
                t_m2c=h.t_m2c,
                fit_residual_m=h.fit_residual_m,
                valid_points=h.valid_points,
                covariance=h.covariance,
                covariance_features=h.covariance_features,
            )
        disc, axis = self.pipeline.symmetry_of(d.class_idx)
        if not disc and axis is None:
            return d
        prev = nearest(self.tracks)
        if prev is not None:
            return replace(d, R_m2c=nearest_equivalent(d.R_m2c, prev.R_m2c, disc, axis))
        return replace(d, R_m2c=canonical(d.R_m2c, disc, axis))

    def _finish(self, detections, frame, stamp_s: float) -> list:
        """Thresholds, instance ids and (mode track) the tracks of the next frame."""
        get = self.get
        objects = select(detections, self.objects, self.class_of_name, publish_thresholds(get))
        for r in objects:
            gate = get("id_gate") * r.obj.diameter
            centres, boxes = [d.t_m2c for d in r.selected], [d.box for d in r.selected]
            r.ids = self.ids.assign(r.name, centres, stamp_s, gate, get("id_grace_s"), boxes)
            r.followed = self.ids.follow(r.name, r.ids)
        self.tracks = [d for r in objects for d in r.selected] if get("mode") == "track" else []
        return objects

    def _mask_instances(self, msg, shape, work_shape) -> list:
        from model.inference.crops import resize_labels
        from model.inference.segnet import instances_from_labels

        labels = image_to_numpy(msg)
        if labels.ndim != 2:
            raise InputProblem("bad_mask", f"mask must be a one-channel label image, got encoding {msg.encoding!r}")
        if labels.shape != tuple(shape):
            raise InputProblem(
                "bad_mask",
                f"mask {labels.shape[1]}x{labels.shape[0]} does not match the rgb image {shape[1]}x{shape[0]}",
            )
        class_of_label = {o.obj_id: i + 1 for i, o in enumerate(self.pipeline.objects)}
        labels = resize_labels(labels, work_shape[1], work_shape[0])
        return instances_from_labels(labels, class_of_label, min_area=self.get("min_area"))
