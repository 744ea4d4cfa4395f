"""The rclpy lifecycle node: RGB-D + CameraInfo in; poses, detections and diagnostics out.

This module only wires ROS to the parts below it (docs/node.md):
* subscription callbacks refuse oversized images (``FrameProcessor.check_size``) and hand the
  rest to the approximate-time synchroniser (sync.py); a completed set goes into a one-slot
  mailbox (worker.py: newer replaces older, counted as dropped), so callbacks never wait;
* one worker thread takes the newest set, runs ``FrameProcessor`` (processing.py: decode,
  segmentation, pose network, voting, refinement, thresholds) and publishes (outputs.py); between stages it
  abandons the frame when the node stops or is deactivated, so nothing is published after that;
* a timer publishes /diagnostics from ``NodeHealth`` and the statuses of health.py;
* ``~/reset`` (std_srvs/Trigger) drops the tracks of mode track: the next frame is detected;
* ``~/estimate`` (std_srvs/Trigger, its own callback group) answers with the next synchronised
  frame after the call; with ``trigger_mode`` only such frames are processed (look-then-grasp).

Bad input never stops the node: each problem is named, logged at most every few seconds per
cause, counted and reported on /diagnostics; the frame yields no pose and the next good frame
is processed normally.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger

from model._version import __version__
from model.inference.checkpoint import CheckpointObject
from model.inference.results import Cancelled
from msg_adapters import (
    MessageAdapterError,
    diagnostic_array,
    diagnostic_status,
    stamp_to_ns,
)

from .executor import no_events_publisher, no_events_subscription
from .health import (
    NodeHealth,
    cause_of,
    estimate_summary,
    node_status,
    object_reports,
    silence_note,
    stale_reports,
    sync_notes,
)
from .outputs import Outputs
from .params import check_value
from .processing import FrameProcessor, InputProblem, Outcome, check_age
from .ros_params import as_double, declare_all
from .sync import ApproximateTimeSync, LatestBySize
from .worker import FrameRequests, LatestSlot, RollingStats, release_free_memory

_JOIN_S = 2.0  # how long stopping waits for the worker to reach a stage boundary
# every input and output takes qos_overrides.<topic>.<subscription|publisher>.<history|depth|reliability>
_QOS_OVERRIDES = {"qos_overriding_options": QoSOverridingOptions.with_default_policies()}


def _sensor_qos() -> QoSProfile:
    """The inputs' default QoS (sensor data: best effort, keep last 5); a new one each, as overrides change it."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)


@dataclass
class _Frame:
    rgb: Image
    depth: Image
    mask: Image | None
    info: CameraInfo | None
    arrived: float  # monotonic time the set completed


class PoseNode(LifecycleNode):
    def __init__(self, node_name: str = "pose_node", **kwargs):
        super().__init__(node_name, **kwargs)
        declare_all(self)
        self.add_pre_set_parameters_callback(lambda params: [as_double(p) for p in params])
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.health = NodeHealth()
        self.state = "unconfigured"  # the lifecycle state, as the transitions below leave it
        self.config_error = ""  # why the last configure failed
        self._proc: FrameProcessor | None = None  # checkpoint, pipeline, object tables
        self._outputs: Outputs | None = None  # the publishers, while configured (outputs.py)
        self._object_info = None  # the VisionInfo ~/object_info latches on activation
        self._subs = []
        self._infos = LatestBySize()  # CameraInfo per image size: a resolution change keeps both usable
        self._topics: list[str] = []  # rgb, depth[, mask]: the synchroniser's inputs, in its order
        self._sync: ApproximateTimeSync | None = None
        self._slot = LatestSlot()
        self._new_windows(self.p("latency_window"))
        self._active = threading.Event()  # set while active: the worker publishes only then
        self._publish_lock = threading.Lock()  # deactivate waits for a publish in progress
        self._last_input: dict[str, float] = {}  # topic -> monotonic time of its last message
        self._last_synced = 0.0  # monotonic time of the last synchronised set (or of activation)
        self._last_sync_seen = (0, 0)  # (matched, received total) at the last diagnostics message
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._requests = FrameRequests()  # ~/estimate calls in waiting
        # /diagnostics from the start, in every state: a failed configure is reported too
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10, **no_events_publisher())
        self._diag_timer = self.create_timer(self.p("diagnostics_period"), self._publish_diagnostics)
        # its own group: a call waits for the worker while the other callbacks go on (multi-threaded executor)
        self.create_service(Trigger, "~/estimate", self._on_estimate, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(Trigger, "~/reset", self._on_reset)
        # the inputs' callbacks in a group that never refuses one: in the (mutually exclusive) default group, a
        # message arriving while another callback of the group runs is handed to the other executor thread,
        # refused, and handed out again until that callback ends (executor.py). They never block, and what they
        # share is locked (sync.py, health.py).
        self._input_group = ReentrantCallbackGroup()

    def p(self, name: str):
        return self.get_parameter(name).value

    @property
    def published_objects(self) -> list[CheckpointObject]:
        """The objects this node publishes (the ``objects`` parameter's; after a successful configure)."""
        return self._proc.published_objects if self._proc is not None else []

    def _new_windows(self, frames: int) -> None:
        self._stats = RollingStats(frames)  # publish time minus the header stamp
        # "ros" = decode + publish (the node's own cost), "arrival" = synchronised set to publish
        self._stage = {k: RollingStats(frames) for k in ("ros", "inference", "arrival")}

    def _on_set_parameters(self, params) -> SetParametersResult:
        for prm in params:
            reason = check_value(prm.name, prm.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        new = {prm.name: prm.value for prm in params}
        get = lambda n: new.get(n, self.p(n))  # noqa: E731
        if self._sync is not None and ({"sync_slop", "sync_queue_size"} & set(new)):
            self._sync.configure(get("sync_queue_size"), get("sync_slop"))
        if self._proc is not None:
            self._proc.reconfigure(get)
            if "mode" in new and new["mode"] != self.p("mode"):
                self._proc.request_reset()
        if "latency_window" in new:
            self._new_windows(new["latency_window"])
        if "diagnostics_period" in new:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(new["diagnostics_period"], self._publish_diagnostics)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._proc = FrameProcessor(self.p)  # reads thresholds through self.p: run-time changes apply
        except Exception as exc:  # a missing or foreign checkpoint, an unknown object, no CUDA, ...
            self.get_logger().error(f"configure failed: {exc}")
            self._proc, self.config_error = None, str(exc)
            return TransitionCallbackReturn.FAILURE
        self.config_error = ""
        self._outputs = Outputs(self, self.published_objects, self._proc.class_of_name, self.p, _QOS_OVERRIDES)
        try:
            method = f"rgbd_pose {__version__}: 6D poses from RGB-D (Tian et al., ICRA 2020); {self._proc.description}"
            self._object_info = self._outputs.write_object_info(str(self._proc.pipeline.checkpoint), method)
        except OSError as exc:  # ~/object_info then points nowhere; the poses do not depend on it
            self.get_logger().warning(f"cannot write the object info file: {exc}")
            self._object_info = None
        mask = [self.p("mask_topic")] if self.p("use_external_mask") else []
        self._topics = [self.p("rgb_topic"), self.p("depth_topic"), *mask]
        self._sync = ApproximateTimeSync(
            len(self._topics),
            self.p("sync_queue_size"),
            self.p("sync_slop"),
            self._on_synced,
            sustain=len(self._topics) + 1,  # one set with all its stamps corrupted alike is no restart
            on_outlier=self._outlier,
        )
        self._stop = threading.Event()  # each worker its own: one abandoned by a stop never runs on
        self._slot.reopen()
        self._infos.clear()
        self._worker = threading.Thread(
            target=self._run_worker, args=(self._stop,), name="pose_node_worker", daemon=True
        )
        self._worker.start()
        self.get_logger().info(
            f"configured: {self._proc.description}; objects {[o.name for o in self.published_objects]}; "
            f"{self._proc.thresholds_note()}"
        )
        self.state = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        for i, topic in enumerate(self._topics):  # rgb, depth[, mask]
            self._subs.append(
                self.create_subscription(
                    Image,
                    topic,
                    lambda m, i=i: self._on_image(i, m),
                    _sensor_qos(),
                    callback_group=self._input_group,
                    **no_events_subscription(),
                    **_QOS_OVERRIDES,
                )
            )
        self._subs.append(
            self.create_subscription(
                CameraInfo,
                self.p("camera_info_topic"),
                self._on_info,
                _sensor_qos(),
                callback_group=self._input_group,
                **no_events_subscription(),
                **_QOS_OVERRIDES,
            )
        )
        self.get_logger().info(f"active: {', '.join(self._topics)}, camera_info {self.p('camera_info_topic')}")
        self._last_input.clear()
        self._last_synced = time.monotonic()
        self._active.set()
        self.state = "active"
        result = super().on_activate(state)
        if self._object_info is not None:  # latched: late subscribers get it too
            self._outputs.object_info.publish(self._object_info)
        return result

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        with self._publish_lock:  # a frame being published finishes first; none is published after this
            self._active.clear()
        self._requests.answer(float("inf"), False, "the node was deactivated")  # every call still waiting
        self._destroy_subscriptions()
        self._slot.clear()
        if self._sync is not None:
            self._sync.clear()
        self.state = "inactive"
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
        self.state = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
        self.state = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def _destroy_subscriptions(self) -> None:
        for s in self._subs:
            self.destroy_subscription(s)
        self._subs = []

    def _stop_worker(self) -> None:
        """Stop the worker: it abandons its frame at the next stage boundary (Cancelled)."""
        with self._publish_lock:
            self._active.clear()
        self._stop.set()
        self._slot.close()
        self._requests.answer(float("inf"), False, "the node is stopping")
        worker, self._worker = self._worker, None
        if worker is not None and worker is not threading.current_thread():
            worker.join(timeout=_JOIN_S)
            if worker.is_alive():  # a daemon thread: it cannot keep the process alive
                self.get_logger().warning(f"worker still busy {_JOIN_S} s after stop; abandoned")

    def _teardown(self) -> None:
        self._destroy_subscriptions()
        self._stop_worker()
        for pub in self._outputs.all() if self._outputs is not None else []:
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        self._outputs = self._object_info = None
        if self._proc is not None:
            self._proc.close()  # the background detector: its thread and its child process
        self._proc = self._sync = None

    def destroy_node(self):
        self._stop_worker()
        if self._proc is not None:  # destroyed without a shutdown: the detector's child goes too
            self._proc.close()
        self.destroy_timer(self._diag_timer)  # no diagnostics from a node being destroyed
        return super().destroy_node()

    # ------------------------------------------------------------------ callbacks (never block)
    # A malformed message is refused here, in O(1) (depth: one vectorised pass), before it can replace anything:
    # checked in the worker, a bad set would take the one-slot mailbox from the good set before it, a bad
    # CameraInfo would be the latest one for its size, and a bad image would sit in the synchroniser's queues.
    def _on_info(self, msg: CameraInfo) -> None:
        self._last_input[self.p("camera_info_topic")] = time.monotonic()
        proc = self._proc
        if proc is not None:
            try:
                proc.check_camera_info(msg)
            except MessageAdapterError as exc:  # the last good one stays the latest
                self._refused(exc, frame=False)
                return
        self._infos.put(msg)

    def _on_image(self, index: int, msg: Image) -> None:
        self._last_input[self._topics[index]] = time.monotonic()
        proc, sync = self._proc, self._sync
        try:  # never queued: a stream of them costs nothing
            if proc is not None:
                proc.check_message(("rgb", "depth", "mask")[index], msg)
        except (InputProblem, MessageAdapterError) as exc:  # counted by its cause (images_too_large, ...)
            self._refused(exc, frame=False)
            return
        if sync is not None:
            sync.add(index, stamp_to_ns(msg.header.stamp), msg)

    def _outlier(self, index: int, stamp_ns: int, newest_ns: int) -> None:
        """The synchroniser dropped a message whose stamp jumped away from its stream's, once (sync.py)."""
        self._problem(
            "stamp_outlier",
            "WARN",
            f"{self._topics[index]} stamp {stamp_ns / 1e9:.3f} s is {(stamp_ns - newest_ns) / 1e9:+.3f} s from its "
            f"stream's newest ({newest_ns / 1e9:.3f} s): dropped, the other messages kept",
            frame=False,
        )

    def _on_synced(self, rgb: Image, depth: Image, mask: Image | None = None) -> None:
        self._last_synced = time.monotonic()
        if self.p("trigger_mode") and not self._requests.wanted(self._last_synced):
            return  # on demand: nobody asked for this frame
        info, proc = self._infos.get(rgb), self._proc
        if proc is not None:
            try:  # before the mailbox: a set refused here leaves the set already waiting there
                proc.check_set(rgb, depth, info, mask)
                check_age(self._age_ms(rgb.header.stamp), self.p("max_age_ms"))
            except (InputProblem, MessageAdapterError) as exc:
                cause = self._refused(exc, frame=True)
                self._requests.answer(self._last_synced, False, f"frame rejected ({cause}): {exc}")
                return
        self._slot.put(_Frame(rgb, depth, mask, info, self._last_synced))

    def _refused(self, exc: Exception, frame: bool) -> str:
        cause, level = cause_of(exc)
        self._problem(cause, level, str(exc), frame=frame)
        return cause

    # ------------------------------------------------------------------ ~/reset
    def _on_reset(self, request, response):
        if self._proc is None:
            response.success, response.message = False, f"not configured (state {self.state})"
            return response
        n = self._proc.request_reset()
        response.success, response.message = True, f"{n} track(s) dropped; the next frame is detected"
        return response

    # ------------------------------------------------------------------ ~/estimate
    def _on_estimate(self, request, response):
        if not self._active.is_set():
            response.success, response.message = False, f"not active (state {self.state})"
            return response
        timeout = self.p("trigger_timeout_s")
        answer = self._requests.wait(timeout)
        if answer is None:
            answer = False, f"no synchronised frame was processed within trigger_timeout_s={timeout:g} s"
        response.success, response.message = answer
        return response

    # ------------------------------------------------------------------ worker
    def _run_worker(self, stop: threading.Event) -> None:
        def check() -> None:  # between pipeline stages: abandon the frame once stopping or deactivated
            if stop.is_set() or not self._active.is_set():
                raise Cancelled()

        while not stop.is_set():
            frame = self._slot.take(timeout=0.2)
            if frame is None:
                continue
            try:
                out = self._process(frame, check)
                if out is not None:
                    self._requests.answer(
                        frame.arrived, True, estimate_summary(out, stamp_to_ns(frame.rgb.header.stamp))
                    )
            except Cancelled:
                self.health.count("frames_abandoned")
                self._requests.answer(
                    frame.arrived, False, "the frame was abandoned: the node is stopping or was deactivated"
                )
            except Exception as exc:  # a bad frame (or a bug): named, counted, and the worker goes on
                try:
                    cause, level = cause_of(exc)
                    text = str(exc) if cause != "internal_error" else f"{type(exc).__name__}: {exc}"
                    self._problem(cause, level, text)
                    self._requests.answer(frame.arrived, False, f"frame rejected ({cause}): {text}")
                    if cause == "internal_error":
                        self.get_logger().debug(traceback.format_exc())
                except Exception:  # reporting itself failed: the worker must still take the next frame
                    traceback.print_exc()
            release_free_memory()  # the frame's buffers back to the system: RSS stays at the live set

    def _problem(self, cause: str, level: str, message: str, frame: bool = True) -> None:
        if not self.health.problem(cause, level, message, time.monotonic(), frame):
            return
        # one call site per severity: rclpy refuses a second severity from the same line (ValueError)
        if level == "ERROR":
            self.get_logger().error(f"frame rejected ({cause}): {message}")
        else:
            self.get_logger().warning(f"frame rejected ({cause}): {message}")

    def _age_ms(self, stamp) -> float:
        return (self.get_clock().now().nanoseconds - stamp_to_ns(stamp)) / 1e6

    def _process(self, f: _Frame, check) -> Outcome | None:
        proc = self._proc
        if proc is None:
            return None
        check_age(self._age_ms(f.rgb.header.stamp), self.p("max_age_ms"))
        out = proc(f.rgb, f.depth, f.info, f.mask, check=check)  # no CameraInfo: InputProblem
        t1 = time.perf_counter()
        with self._publish_lock:
            check()  # deactivated meanwhile: nothing is published
            self._publish(out)
        self._stats.add(self._age_ms(f.rgb.header.stamp) / 1e3)  # from the header stamp: transport included
        self._stage["arrival"].add(time.monotonic() - f.arrived)
        self._stage["inference"].add(out.inference_s)
        self._stage["ros"].add(out.decode_s + time.perf_counter() - t1)
        return out

    def _publish(self, out: Outcome) -> None:
        self._outputs.publish(out)
        if out.tracked:
            self.health.count("frames_tracked")
        self.health.count("tracks_lost", len(out.lost))
        if out.merged:
            self.health.count("background_detections")
        if out.deferred:
            self.health.count("redetections_deferred")
        if out.depth_out_of_range:
            self.health.count("frames_depth_out_of_range")
        if out.detector_error is not None:  # the tracks went on; the frame itself was good
            self._problem("detection_failed", "WARN", f"background detection failed: {out.detector_error}", frame=False)
        published = {o.obj_id: o.name for o in self.published_objects}
        reports = object_reports(out, published, self.p("warn_sigma"), self.p("warn_inlier_ratio"))
        self.health.frame_done(reports, out.n_detections)

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        inputs, reports, counts = self.health.take()
        sync, notes = self._sync, []
        if sync is not None:
            st = sync.stats
            notes = sync_notes(st.received, st.matched, self._last_sync_seen, self._topics, self.p("sync_slop"))
            self._last_sync_seen = (st.matched, sum(st.received))
        if self._active.is_set():
            now = time.monotonic()
            since = now - self._last_synced
            silence = silence_note(
                now, since, self._last_input, [*self._topics, self.p("camera_info_topic")], self.p("stale_after_s")
            )
            if silence is not None:
                notes.insert(0, silence)
                reports = stale_reports(reports, since)  # the last frame's statuses are not current
        proc = self._proc
        node = node_status(
            notes,
            self.config_error,
            self.state,
            self._stats,
            self._stage,
            counts,
            self._slot,
            sync,
            proc.device if proc is not None else "cpu",
            proc.description if proc is not None else "",
        )
        name = self.get_name()
        statuses = [inputs, node, *reports]
        self._diag_pub.publish(
            diagnostic_array(
                [diagnostic_status(f"{name}: {s.name}", s.level, s.message, name, s.values) for s in statuses],
                self.get_clock().now().to_msg(),
            )
        )
