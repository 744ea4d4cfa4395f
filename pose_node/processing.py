"""One frame, messages in, selected detections out: the part of pose_node that replay shares.

``FrameProcessor`` loads a checkpoint the way the node's configure does and turns one
synchronised (rgb, depth, CameraInfo[, label mask]) set into detections, applying the
node's thresholds. The node publishes its result; ``rgbd-pose replay-eval`` in its
in-process mode calls it directly on messages read from a bag, so both paths run the
same code and (voting is seeded per frame) give the same poses for the same frame.

The stream's state (tracks, their common motion, the re-detection schedule, instance ids) is a
``model.inference.sequence.FrameSequence``, shared with the bench and ``rgbd-pose evaluate --param
mode=track``; this module adds the messages' checks and decoding and, with ``background_detection``,
the detector beside the frame path (background.py: in a child process, or on a thread with
``detector_process`` false), whose detections are merged into the tracks on a later frame.

No rclpy here: parameters come through a getter (the node's ``get_parameter``, or the
defaults of pose_node/params.py with overrides).
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from model.inference.crops import working_frame
from model.inference.publish import PUBLISH_FILE, read_chosen_thresholds
from model.inference.sequence import FrameSequence, ObjectResult, detect
from msg_adapters import (
    ImageSizeMismatchError,
    camera_info_to_intrinsics,
    check_image,
    decode_rgbd_frame,
    depth_valid_pixels,
    image_to_numpy,
    stamp_to_ns,
)

from .background import BackgroundDetector, DetectorProcess, DetectorSpec, Job
from .params import inference_options, pipeline_config, publish_thresholds, sequence_settings, track_config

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


def _torch_threads(get) -> int:
    """torch's threads, in this process and the detector's: ``torch_threads``, or 0 = one fewer than the cores."""
    return get("torch_threads") or max(1, (os.cpu_count() or 1) - 1)


def parse_object_names(spec: str) -> list[str]:
    """The ``objects`` parameter ("mug, duck") as names; empty = every object of the checkpoint."""
    return [s.strip() for s in str(spec).split(",") if s.strip()]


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
    lost: list[str] = field(default_factory=list)  # why tracks were lost on this frame
    # mode track with background_detection: a detection of an earlier frame was merged into the tracks on this one
    merged: bool = False
    detector_error: str | None = None  # that detection failed: why (the tracks went on)
    depth_out_of_range: int = 0  # measured depth pixels outside [1 mm, max_depth_m], made invalid
    deferred: bool = False  # a re-detection was due by redetect_period_s, deferred: nothing had changed


class FrameProcessor:
    """Checkpoint + parameters -> a callable from one message set to an :class:`Outcome`."""

    def __init__(self, get: Callable[[str], object]):
        import torch

        from model.inference.confidence import CONFIDENCE_FILE
        from model.inference.pipeline import PosePipeline
        from pose_node.install import resolve_checkpoint

        self.get = get
        device = get("device")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        elif device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("device is 'cuda' but torch sees no CUDA device; use device:=cpu or auto")
        torch.set_num_threads(_torch_threads(get))
        ckpt = resolve_checkpoint(get("checkpoint"))
        self.pipeline = PosePipeline.from_checkpoint(ckpt, pipeline_config(get), device, inference_options(get))
        if self.pipeline.seg_net is None and not get("use_external_mask"):
            raise RuntimeError(
                f"{ckpt} has no seg.pt: set use_external_mask:=true and publish labels on "
                f"{get('mask_topic')}, or use a checkpoint with a segmentation network"
            )
        try:
            self.chosen = read_chosen_thresholds(ckpt)  # the checkpoint's min_seg_score / min_confidence, or {}
        except ValueError as exc:
            raise RuntimeError(f"{exc}: mend or remove it (the node's defaults then apply)") from exc
        limits = self.publish_limits()
        if self.pipeline.confidence is None and limits.min_confidence > 0:
            raise RuntimeError(
                f"min_confidence is {limits.min_confidence} but {ckpt} has no {CONFIDENCE_FILE}: "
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
        published = [o for o in objects if not wanted or o.name in wanted]  # the `objects` parameter's
        # the stream's state: tracks, motion, re-detection schedule, instance ids (model/inference/sequence.py)
        self.sequence = FrameSequence(self.pipeline, published)
        self.published_objects = self.sequence.published
        self.class_of_name = self.sequence.class_of_name
        self.wanted_classes = self.sequence.wanted_classes
        self._reset_pending = False  # request_reset() from another thread; the next frame resets
        self._background = None  # background.BackgroundDetector, started by the first frame that needs it
        self._detector_process = None  # background.DetectorProcess (detector_process), started on first use
        self.device = device
        if get("warm_up"):  # the first calls' one-time costs now, not on the first frame
            self.pipeline.warm_up()
        if get("mode") == "track":  # the tracks' nearest-point grids now, not on the first tracked frame
            self.pipeline.tracking_grids(sorted(c - 1 for c in self.wanted_classes), track_config(get))
            if get("background_detection") and get("detector_process"):  # loaded before the first frame
                self._child().start()
        pose = self.pipeline.pose_net
        n_params = sum(t.numel() for t in pose.parameters()) / 1e6
        self.description = (
            f"{ckpt} (trained by rgbd_pose {self.pipeline.pose_meta.get('code_version', '?')}; "
            f"pose net {n_params:.2f} M parameters, {pose.cfg.n_anchors} anchors, "
            f"{'seg net' if self.pipeline.seg_net is not None else 'external masks'})"
        )

    def publish_limits(self):
        """The PublishThresholds in force now (the parameters', a -1 one the checkpoint's publish.json)."""
        return publish_thresholds(self.get, self.chosen)

    def thresholds_note(self) -> str:
        """The publish thresholds in force on min_seg_score and min_confidence, and where each comes from."""
        limits = self.publish_limits()
        parts = []
        for name in ("min_seg_score", "min_confidence"):
            source = "parameter" if self.get(name) >= 0 else (PUBLISH_FILE if name in self.chosen else "default")
            parts.append(f"{name} {getattr(limits, name):g} ({source})")
        return "publishes at " + ", ".join(parts)

    def reconfigure(self, get) -> None:
        """Pipeline settings from run-time parameters not yet visible through ``self.get`` (on-set callback)."""
        self.pipeline.cfg = pipeline_config(get)

    def check_size(self, name: str, msg) -> None:
        limit = self.get("max_image_pixels")
        if int(msg.width) * int(msg.height) > limit:
            raise InputProblem(
                "image_too_large", f"{name} image {msg.width}x{msg.height} exceeds max_image_pixels={limit}"
            )

    def check_message(self, role: str, msg) -> None:
        """The checks of one Image as it arrives, before it is queued (role "rgb", "depth" or "mask"): its size
        against max_image_pixels, its layout (msg_adapters.check_image: encoding for the role, step, data length)
        and, for depth, at least min_points pixels of valid depth (one vectorised pass). Raises InputProblem or
        msg_adapters.MessageAdapterError."""
        self.check_size(role, msg)
        check_image(msg, role)
        if role == "depth":
            # every frame of the stream arrives here: a count on every 4th row and column, a lower bound, is
            # enough almost always; the whole count only where that is short of the limits
            max_m, pixels = self.get("max_depth_m"), int(msg.width) * int(msg.height)
            need = max(self.get("min_points"), self.get("min_valid_depth_fraction") * pixels)
            if depth_valid_pixels(msg, max_m, stride=4) < need:
                self._check_valid_depth(depth_valid_pixels(msg, max_m), msg)

    def _check_valid_depth(self, valid: int, msg) -> None:
        """InputProblem no_valid_depth when fewer than min_points pixels, or fewer than min_valid_depth_fraction of
        them, hold valid depth."""
        get = self.get
        pixels = int(msg.width) * int(msg.height)
        fraction = get("min_valid_depth_fraction")
        if valid < get("min_points") or valid < fraction * pixels:
            raise InputProblem(
                "no_valid_depth",
                f"depth image ({msg.encoding}, {msg.width}x{msg.height}) has {valid} pixels of valid depth "
                f"(0.001 .. max_depth_m={get('max_depth_m'):g} m), {100.0 * valid / max(pixels, 1):.1f}%: fewer "
                f"than min_points={get('min_points')} or min_valid_depth_fraction={fraction:g}",
            )

    def check_camera_info(self, msg):
        """A CameraInfo as it arrives, before it can replace the latest one (finite K, positive focal lengths, a
        size, ROI and binning that fit): raises msg_adapters.InvalidCameraInfoError."""
        return camera_info_to_intrinsics(msg, rectified=self.get("rectified"))

    def check_set(self, rgb, depth, info, mask=None) -> None:
        """The O(1) checks of a synchronised set before it goes to the worker: rgb and depth (and the mask) of
        one size, a CameraInfo that describes it. Raises InputProblem or msg_adapters.MessageAdapterError."""
        size = (int(rgb.height), int(rgb.width))
        if (int(depth.height), int(depth.width)) != size:
            raise ImageSizeMismatchError(
                f"rgb Image is {rgb.width}x{rgb.height} but depth Image is {depth.width}x{depth.height} "
                "(width x height); depth must be registered to colour"
            )
        if mask is not None and (int(mask.height), int(mask.width)) != size:
            raise InputProblem(
                "bad_mask", f"mask {mask.width}x{mask.height} does not match the rgb image {rgb.width}x{rgb.height}"
            )
        if info is None:
            raise InputProblem("no_camera_info", f"no CameraInfo received on {self.get('camera_info_topic')} yet")
        camera_info_to_intrinsics(info, rectified=self.get("rectified"), image_shape=size)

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
        frame = decode_rgbd_frame(rgb, depth, info, rectified=get("rectified"), max_depth_m=get("max_depth_m"))
        self._check_valid_depth(int(np.count_nonzero(frame.depth_m)), depth)
        # every later stage at a bounded size: a large frame costs what one of max_working_pixels costs
        work = working_frame(frame.rgb, frame.depth_m, frame.camera.K, get("max_working_pixels"))
        instances = None  # the label image's; else the segmentation's (background.detect)
        if mask is not None:  # refused here, before anything of the tracks or the detector has changed
            self.check_size("mask", mask)
            instances = self._mask_instances(mask, frame.rgb.shape[:2], work.depth_m.shape)
        t_decode = time.perf_counter() - t0
        check()
        out = self._estimate(frame, work, mask is not None, instances, t0, t_decode, check)
        out.depth_out_of_range = frame.depth_out_of_range
        return out

    @property
    def tracks(self) -> list:
        """The detections followed onto the next frame (mode track)."""
        return self.sequence.tracks

    def _estimate(self, frame, work, external_mask: bool, instances, t0: float, t_decode: float, check) -> Outcome:
        seq, s = self.sequence, sequence_settings(self.get, self.chosen)
        stamp_s = stamp_to_ns(frame.header.stamp) / 1e9
        if self._reset_pending:
            self._reset_pending = False
            seq.reset()
            self._cancel_background()
        held, lost = [], []  # (key, Detection): the tracks followed on this frame
        if seq.can_track(stamp_s, external_mask, s):
            held, lost = seq.follow(work.depth_m, work.K, s)
            if held and self._background_on():
                return self._tracked_with_background(frame, work, stamp_s, held, lost, t0, t_decode, s)
            deferred = seq.deferred
            step = seq.tracked_step(held, lost, stamp_s, s, work.depth_m, work.K)
            if step is not None:
                return replace(self._outcome(frame, work, step, t0, t_decode), deferred=seq.deferred > deferred)
            check()
        # the whole pipeline on this frame: the first, one after a reset or a stamp that went back, mode detect,
        # every track lost, or (background_detection off) a track lost or redetect_period_s passed
        self._cancel_background()
        step = seq.detected_step(work.rgb, work.depth_m, work.K, stamp_s, held, lost, s, instances, check)
        return self._outcome(frame, work, step, t0, t_decode)

    def _outcome(self, frame, work, step, t0: float, t_decode: float) -> Outcome:
        inference_s = time.perf_counter() - t0 - t_decode
        n = step.n_detections
        return Outcome(frame, step.objects, step.skipped, n, t_decode, inference_s, work.scale, step.tracked, step.lost)

    def _tracked_with_background(self, frame, work, stamp_s, held, lost, t0, t_decode, s) -> Outcome:
        """A tracked frame beside the background detector: merge the detection it finished, if any, and hand it
        this frame when one is due (a track lost since the last, or ``redetection_due``: its period)."""
        bg, seq = self._background, self.sequence
        done = bg.take()
        tracks, skipped, error = [x for _, x in held], [], None
        if done is not None and done.error is not None:
            error = done.error
        elif done is not None:
            tracks, skipped = seq.merge_detections(done.detections, done.job.held, held, s), done.skipped
            seq.detected_s = done.job.stamp_s
            seq.requested_s = stamp_s  # the next one a period after this result: the detector is not kept busy
            seq.reference = None  # the scene to compare with: this frame's, with the merged tracks
        deferred = seq.deferred
        due = seq.want_detection or seq.redetection_due(seq.requested_s, stamp_s, work.depth_m, work.K, tracks, s)
        if due and bg.submit(Job(work.rgb, work.depth_m, work.K, stamp_s, held)):
            seq.requested_s, seq.want_detection = stamp_s, False
        t1 = time.perf_counter()
        merged = done is not None and error is None
        objects = seq.finish(tracks, stamp_s, s, tracked=not merged)
        return Outcome(
            frame,
            objects,
            skipped,
            len(tracks),
            t_decode,
            t1 - t0 - t_decode,
            work.scale,
            True,
            lost,
            merged,
            error,
            deferred=seq.deferred > deferred,
        )

    def _background_on(self) -> bool:
        """Whether detections run beside the frame path (starting the detector on first use)."""
        if not self.get("background_detection") or self.get("mode") != "track":
            self._cancel_background()
            return False
        if self._background is None:
            self._background = BackgroundDetector(self._detect_job)
        return True

    def _detect_job(self, job, check) -> tuple[list, list]:
        """The background detector's work: segmentation and poses of ``job``'s frame, its tracks as priors; in
        the child process with ``detector_process`` (the thread then only waits), else on the thread."""
        request = self.sequence.request(job.rgb, job.depth_m, job.K, job.held, sequence_settings(self.get, self.chosen))
        if self.get("detector_process"):
            return self._child().detect(request)
        self._close_detector_process()
        return detect(self.pipeline, request, check)

    def _child(self):
        """The background.DetectorProcess (created, not started, on first use)."""
        if self._detector_process is None:
            get = self.get
            options = inference_options(get)
            spec = DetectorSpec(
                str(self.pipeline.checkpoint), pipeline_config(get), self.device, options, _torch_threads(get)
            )
            self._detector_process = DetectorProcess(spec)
        return self._detector_process

    def _close_detector_process(self) -> None:
        proc, self._detector_process = self._detector_process, None
        if proc is not None:
            proc.close()

    def _cancel_background(self) -> None:
        if self._background is not None:
            self._background.cancel()

    def close(self) -> None:
        """Stop the background detector's thread and process (the node's cleanup and shutdown)."""
        bg, self._background = self._background, None
        if bg is not None:
            bg.close()
        self._close_detector_process()

    def request_reset(self) -> int:
        """Forget every track before the next frame, which is then detected (``~/reset``, or a change of
        ``mode``); safe from any thread. Returns how many tracks there were."""
        self._reset_pending = True
        return len(self.sequence.tracks)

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
