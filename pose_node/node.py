"""The rclpy lifecycle node: RGB-D + CameraInfo in, a PoseStamped per object and diagnostics out.

Threads (docs/node.md):
* executor callbacks only decode stamps and hand messages to the approximate-time
  synchroniser; a completed set goes into a one-slot mailbox (newer replaces
  older, counted as dropped), so callbacks never wait for inference;
* one worker thread takes the newest set, decodes it (msg_adapters), runs
  model.inference.pipeline.PosePipeline (segmentation -> one pose batch -> voting) and
  publishes;
* a timer publishes /diagnostics every ``diagnostics_period`` seconds.

Bounded and interruptible (docs/node.md, "Reliability"): an image larger than
``max_image_pixels`` is rejected in its callback, before it is queued; a frame is
scaled to ``max_working_pixels`` after decoding; a frame older than ``max_age_ms`` by
its header stamp is dropped; the worker checks between pipeline stages whether the
node is stopping or was deactivated and then abandons the frame, so shutdown takes
one stage at most and nothing is published after deactivate.

Bad input never stops the node: each problem is named (the adapter's exception
type and message), logged at most every few seconds per cause, counted and
reported as ERROR/WARN on /diagnostics; the frame yields no pose and the next
good frame is processed normally. A pose is published only for a detection the
pipeline computed, with a voting centre that is not degenerate and sigma and
inlier ratio inside the thresholds.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections import Counter, OrderedDict
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.parameter import Parameter as RclpyParameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import MarkerArray

from model.inference.checkpoint import CheckpointObject
from model.inference.pipeline import Cancelled
from msg_adapters import (
    OverlayPose,
    debug_image,
    diagnostic_array,
    diagnostic_status,
    marker_array,
    mesh_marker,
    pose_array,
    pose_stamped,
)

from .health import Status, cause_of, input_status, object_reports, silence_note, stale_reports, sync_notes
from .params import PARAMS, Param, check_value
from .processing import FrameProcessor, InputProblem, Outcome
from .sync import ApproximateTimeSync
from .worker import LatestSlot, RollingStats, release_free_memory

_LOG_EVERY_S = 5.0  # throttle: one log line per problem cause per this many seconds
_JOIN_S = 2.0  # how long stopping waits for the worker to reach a stage boundary
_COLORS = [(0, 255, 0), (255, 64, 64), (64, 128, 255), (255, 200, 0), (255, 0, 255), (0, 255, 255)]


@dataclass
class _Frame:
    rgb: Image
    depth: Image
    mask: Image | None
    info: CameraInfo | None
    arrived: float  # monotonic time the set completed


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


_INFOS_KEPT = 4  # CameraInfo per image size: a camera that changes resolution keeps frames of both sizes usable


def _descriptor(p: Param) -> ParameterDescriptor:
    kind = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
            float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}[type(p.default)]  # fmt: skip
    d = ParameterDescriptor(name=p.name, type=kind, description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.range is not None and isinstance(p.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]), to_value=float(p.range[1]))]
    elif p.range is not None and isinstance(p.default, int):
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    return d


class PoseNode(LifecycleNode):
    def __init__(self, node_name: str = "pose_node", **kwargs):
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self.add_pre_set_parameters_callback(self._coerce_parameters)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._lock = threading.Lock()  # guards the counters and reports below
        self._proc: FrameProcessor | None = None  # checkpoint, pipeline, object tables (processing.py)
        self._objects: list[CheckpointObject] = []  # the published objects
        self._pubs: dict[str, tuple] = {}
        self._subs = []
        self._infos: OrderedDict[tuple[int, int], CameraInfo] = OrderedDict()  # (width, height) -> latest, newest last
        self._topics: list[str] = []  # rgb, depth[, mask]: the synchroniser's inputs, in its order
        self._slot = LatestSlot()
        self._stats = RollingStats(self.p("latency_window"))  # publish time minus the header stamp
        # per-stage times [s] of processed frames: "ros" = decode + publish (the node's own overhead),
        # "arrival" = from the synchronised set's arrival to publishing (without transport)
        self._stage = {k: RollingStats(self.p("latency_window")) for k in ("ros", "inference", "arrival")}
        self._active = threading.Event()  # set while active: the worker publishes only then
        self._publish_lock = threading.Lock()  # deactivate waits for a publish in progress
        self._last_input: dict[str, float] = {}  # topic -> monotonic time of its last message
        self._last_synced = 0.0  # monotonic time of the last synchronised set (or of activation)
        self._too_old = self._abandoned = self._too_large = 0
        self._sync: ApproximateTimeSync | None = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._markers_pub = self._debug_pub = None
        self._problems: Counter = Counter()  # cause -> frames since the last diagnostics message
        self._problem_msgs: dict[str, tuple[str, str]] = {}  # cause -> (level, last message)
        self._problem_total = 0
        self._last_log: dict[str, float] = {}
        self._reports: list[Status] = []
        self._processed = 0
        self._last_detections = 0
        self._config_error = ""
        self._last_sync_seen = (0, 0)  # (matched, received total) at the last diagnostics message
        self._model_desc = ""
        self._device = "cpu"
        # /diagnostics from the start, in every state: a failed configure is reported too
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(self.p("diagnostics_period"), self._publish_diagnostics)

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        # `-p max_sigma:=1` arrives as an integer; for a double parameter that is what the user
        # meant, so take it as 1.0 rather than fail (rclpy keeps the overrides in this dict).
        overrides = getattr(self, "_parameter_overrides", {})
        for p in PARAMS:
            o = overrides.get(p.name)
            if isinstance(p.default, float) and o is not None and o.type_ == RclpyParameter.Type.INTEGER:
                overrides[p.name] = RclpyParameter(p.name, RclpyParameter.Type.DOUBLE, float(o.value))
        for p in PARAMS:
            try:
                self.declare_parameter(p.name, p.default, _descriptor(p))
            except Exception as exc:  # type/range errors of overrides from -p or a params file
                raise ValueError(
                    f"parameter {p.name!r}: {exc}. Expected a {type(p.default).__name__}"
                    + (f" in [{p.range[0]}, {p.range[1]}]" if p.range else "")
                    + (" (write 1.0, not 1, for a double)" if isinstance(p.default, float) else "")
                ) from exc
            reason = check_value(p.name, self.get_parameter(p.name).value)
            if reason:
                raise ValueError(f"parameter {reason}")

    def _coerce_parameters(self, params: list) -> list:
        """Pre-set callback: an integer for a double parameter (SetParameters, `ros2 param set`) becomes a double."""
        out = []
        for prm in params:
            spec = next((q for q in PARAMS if q.name == prm.name), None)
            if spec is not None and isinstance(spec.default, float) and prm.type_ == RclpyParameter.Type.INTEGER:
                prm = RclpyParameter(prm.name, RclpyParameter.Type.DOUBLE, float(prm.value))
            out.append(prm)
        return out

    def p(self, name: str):
        return self.get_parameter(name).value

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
        if "latency_window" in new:
            self._stats = RollingStats(new["latency_window"])
            self._stage = {k: RollingStats(new["latency_window"]) for k in self._stage}
        if "diagnostics_period" in new:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(new["diagnostics_period"], self._publish_diagnostics)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._load_model()
        except Exception as exc:  # a missing or foreign checkpoint, an unknown object, no CUDA, ...
            self.get_logger().error(f"configure failed: {exc}")
            self._proc = None
            self._config_error = str(exc)
            return TransitionCallbackReturn.FAILURE
        self._config_error = ""
        for o in self._objects:
            self._pubs[o.name] = (
                self.create_lifecycle_publisher(PoseStamped, f"~/{o.name}/pose", 10),
                self.create_lifecycle_publisher(PoseArray, f"~/{o.name}/poses", 10),
            )
        self._markers_pub = self.create_lifecycle_publisher(MarkerArray, "~/markers", 1)
        self._debug_pub = self.create_lifecycle_publisher(Image, "~/debug_image", 1)
        mask = [self.p("mask_topic")] if self.p("use_external_mask") else []
        self._topics = [self.p("rgb_topic"), self.p("depth_topic"), *mask]
        self._sync = ApproximateTimeSync(len(self._topics), self.p("sync_queue_size"), self.p("sync_slop"),
                                         self._on_synced)  # fmt: skip
        self._stop = threading.Event()  # each worker its own: one abandoned by a stop never runs on
        self._slot.reopen()
        self._infos.clear()
        self._worker = threading.Thread(target=self._run_worker, args=(self._stop,), name="pose_node_worker",
                                        daemon=True)  # fmt: skip
        self._worker.start()
        self.get_logger().info(f"configured: {self._model_desc}; objects {[o.name for o in self._objects]}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.p("qos_depth"),
            reliability=ReliabilityPolicy.BEST_EFFORT if self.p("qos_reliability") == "best_effort"
            else ReliabilityPolicy.RELIABLE,
        )  # fmt: skip
        self._subs = [
            self.create_subscription(Image, self.p("rgb_topic"), lambda m: self._on_image(0, m), qos),
            self.create_subscription(Image, self.p("depth_topic"), lambda m: self._on_image(1, m), qos),
            self.create_subscription(CameraInfo, self.p("camera_info_topic"), self._on_info, qos),
        ]
        if self.p("use_external_mask"):
            self._subs.append(self.create_subscription(Image, self.p("mask_topic"), lambda m: self._on_image(2, m),
                                                       qos))  # fmt: skip
        self.get_logger().info(f"active: rgb {self.p('rgb_topic')}, depth {self.p('depth_topic')}, "
                               f"camera_info {self.p('camera_info_topic')}")  # fmt: skip
        self._last_input.clear()
        self._last_synced = time.monotonic()
        self._active.set()
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        with self._publish_lock:  # a frame being published finishes first; none is published after this
            self._active.clear()
        self._destroy_subscriptions()
        self._slot.clear()
        if self._sync is not None:
            self._sync.clear()
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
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
        worker = self._worker
        if worker is not None and worker is not threading.current_thread():
            worker.join(timeout=_JOIN_S)
            if worker.is_alive():  # a daemon thread: it cannot keep the process alive
                self.get_logger().warning(f"worker still busy {_JOIN_S} s after stop; abandoned")
        self._worker = None

    def _teardown(self) -> None:
        self._destroy_subscriptions()
        self._stop_worker()
        for pose_pub, poses_pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pose_pub)
            self.destroy_lifecycle_publisher(poses_pub)
        self._pubs = {}
        for pub in (self._markers_pub, self._debug_pub):
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        self._markers_pub = self._debug_pub = None
        self._proc = None
        self._sync = None

    def destroy_node(self):
        self._stop_worker()
        return super().destroy_node()

    def _load_model(self) -> None:
        proc = FrameProcessor(self.p)  # reads thresholds through self.p, so run-time changes apply per frame
        self._objects = proc.objects
        self._device, self._model_desc = proc.device, proc.description
        self._proc = proc

    # ------------------------------------------------------------------ callbacks (never block)
    @property
    def _info(self) -> CameraInfo | None:
        """The latest CameraInfo of any size."""
        return next(reversed(self._infos.values()), None)

    def _on_info(self, msg: CameraInfo) -> None:
        self._last_input[self.p("camera_info_topic")] = time.monotonic()
        key = (int(msg.width), int(msg.height))
        self._infos.pop(key, None)
        self._infos[key] = msg
        while len(self._infos) > _INFOS_KEPT:
            self._infos.popitem(last=False)

    def _on_image(self, index: int, msg: Image) -> None:
        self._last_input[self._topics[index]] = time.monotonic()
        proc = self._proc
        try:  # never queued: a stream of them costs nothing
            if proc is not None:
                proc.check_size(("rgb", "depth", "mask")[index], msg)
        except InputProblem as exc:
            with self._lock:
                self._too_large += 1
            self._problem(exc.cause, exc.level, str(exc), frame=False)
            return
        sync = self._sync
        if sync is not None:
            sync.add(index, _stamp_ns(msg), msg)

    def _on_synced(self, rgb: Image, depth: Image, mask: Image | None = None) -> None:
        self._last_synced = time.monotonic()
        self._slot.put(_Frame(rgb, depth, mask, self._info_for(rgb), self._last_synced))

    def _info_for(self, rgb: Image) -> CameraInfo | None:
        """The latest CameraInfo of the image's size, else the latest one (decoding then names the mismatch)."""
        return self._infos.get((int(rgb.width), int(rgb.height)), self._info)

    # ------------------------------------------------------------------ worker
    def _run_worker(self, stop: threading.Event) -> None:
        while not stop.is_set():
            frame = self._slot.take(timeout=0.2)
            if frame is None:
                continue
            try:
                self._handle(frame, stop)
            except Exception:  # reporting itself failed: the worker must still take the next frame
                traceback.print_exc()
            release_free_memory()  # the frame's buffers back to the system: RSS stays at the live set

    def _handle(self, frame: _Frame, stop: threading.Event) -> None:
        try:
            self._process(frame, stop)
        except Cancelled:
            with self._lock:
                self._abandoned += 1
        except Exception as exc:  # a bad frame (or a bug): named, counted, and the worker goes on
            cause, level = cause_of(exc)
            self._problem(cause, level, str(exc) if cause != "internal_error" else f"{type(exc).__name__}: {exc}")
            if cause == "internal_error":
                self.get_logger().debug(traceback.format_exc())

    def _problem(self, cause: str, level: str, message: str, frame: bool = True) -> None:
        """Count and report a rejected input; ``frame``: a synchronised frame (else a single message)."""
        with self._lock:
            self._problems[cause] += 1
            self._problem_total += frame
            self._problem_msgs[cause] = (level, message)
            now = time.monotonic()
            log = now - self._last_log.get(cause, -1e9) >= _LOG_EVERY_S
            if log:
                self._last_log[cause] = now
        if not log:
            return
        # one call site per severity: rclpy refuses a second severity from the same line (ValueError)
        if level == "ERROR":
            self.get_logger().error(f"frame rejected ({cause}): {message}")
        else:
            self.get_logger().warning(f"frame rejected ({cause}): {message}")

    def _checker(self, stop: threading.Event):
        """The check between pipeline stages: abandon the frame once its worker stops or the node is deactivated."""

        def check() -> None:
            if stop.is_set() or not self._active.is_set():
                raise Cancelled()

        return check

    def _age_ms(self, stamp_ns: int) -> float:
        return (self.get_clock().now().nanoseconds - stamp_ns) / 1e6

    def _process(self, f: _Frame, stop: threading.Event) -> None:
        proc = self._proc
        if proc is None:
            return
        max_age = self.p("max_age_ms")
        if max_age > 0:
            age = self._age_ms(_stamp_ns(f.rgb))
            if age > max_age:
                with self._lock:
                    self._too_old += 1
                raise InputProblem("frame_too_old", f"frame stamped {age:.0f} ms ago, older than max_age_ms="
                                   f"{max_age:g} (a camera clock out of step with this machine's needs "
                                   "max_age_ms:=0 or time synchronisation)", level="WARN")  # fmt: skip
        check = self._checker(stop)
        out = proc(f.rgb, f.depth, f.info, f.mask, check=check)  # no CameraInfo: InputProblem
        t1 = time.perf_counter()
        with self._publish_lock:
            check()  # deactivated meanwhile: nothing is published
            self._publish(proc, out, f)
        self._stage["inference"].add(out.inference_s)
        self._stage["ros"].add(out.decode_s + time.perf_counter() - t1)

    def _publish(self, proc: FrameProcessor, out: Outcome, f: _Frame) -> None:
        overlay, markers = [], []
        want_debug, want_markers = self.p("publish_debug"), self.p("publish_markers")
        frame = out.frame
        header = frame.header
        for r in out.objects:
            o, ok = r.obj, r.selected
            c = proc.class_of_name[r.name]
            pose_pub, poses_pub = self._pubs[o.name]
            if ok:
                pose_pub.publish(pose_stamped(ok[0].R_m2c, ok[0].t_m2c, header))
            poses_pub.publish(pose_array([d.R_m2c for d in ok], [d.t_m2c for d in ok], header))
            for k, d in enumerate(ok):  # built only when enabled: a mesh marker costs ~10 ms per pose
                if want_debug:
                    overlay.append(OverlayPose(d.R_m2c, d.t_m2c, o.model_points.numpy(),
                                               _COLORS[(c - 1) % len(_COLORS)], o.name))  # fmt: skip
                if want_markers:
                    markers.append(mesh_marker(o.mesh_vertices.numpy(), o.mesh_faces.numpy(), d.R_m2c,
                                               d.t_m2c, header, ns=o.name, marker_id=k))  # fmt: skip
        reports = object_reports(out, {o.obj_id: o.name for o in self._objects}, self.p("warn_sigma"),
                                 self.p("warn_inlier_ratio"))  # fmt: skip
        if want_markers:
            self._markers_pub.publish(marker_array(markers))
        if want_debug:
            self._debug_pub.publish(debug_image(frame.rgb, frame.camera.K, overlay, header))
        self._stats.add(self._age_ms(_stamp_ns(f.rgb)) / 1e3)  # from the header stamp: transport included
        self._stage["arrival"].add(time.monotonic() - f.arrived)
        with self._lock:
            self._processed += 1
            self._reports = reports
            self._last_detections = out.n_detections

    # ------------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        pub = self._diag_pub
        if pub is None:
            return
        name = self.get_name()
        with self._lock:
            problems, self._problems = self._problems, Counter()
            messages = dict(self._problem_msgs)
            reports = list(self._reports)
            processed, rejected = self._processed, self._problem_total
            detections = self._last_detections
            too_old, abandoned, too_large = self._too_old, self._abandoned, self._too_large
        sync = self._sync
        stats = self._stats.summary()
        statuses = [input_status(problems, messages)]
        notes, unsynced, received = [], 0, 0
        if sync is not None:
            st = sync.stats
            unsynced, received = sum(st.evicted), sum(st.received)
            notes = sync_notes(st.received, st.matched, self._last_sync_seen, self._topics,
                               self.p("sync_slop"))  # fmt: skip
            self._last_sync_seen = (st.matched, received)
        if self._active.is_set():
            now = time.monotonic()
            since = now - self._last_synced
            silence = silence_note(now, since, self._last_input, [*self._topics, self.p("camera_info_topic")],
                                   self.p("stale_after_s"))  # fmt: skip
            if silence is not None:
                notes.insert(0, silence)
                reports = stale_reports(reports, since)  # the last frame's statuses are not current
        level = "WARN" if notes else "OK"
        if self._config_error_text():
            level, notes = "ERROR", [f"not configured: {self._config_error_text()}"]
        dropped = self._slot.dropped
        values = {
            "state": self._state_label(), "rate_hz": stats["rate_hz"], "latency_p50_ms": stats["latency_p50_ms"],
            "latency_p95_ms": stats["latency_p95_ms"], "frames_processed": processed, "frames_dropped": dropped,
            "frames_rejected": rejected, "detections_last_frame": detections, "unsynced_dropped": unsynced,
            "messages_received": received, "frames_synchronised": self._slot.put_count,
            "frames_too_old": too_old, "frames_abandoned": abandoned, "images_too_large": too_large,
            "sync_resets": sync.stats.resets if sync is not None else 0,
            "since_arrival_p50_ms": self._stage["arrival"].summary()["latency_p50_ms"],
            "inference_p50_ms": self._stage["inference"].summary()["latency_p50_ms"],
            "ros_overhead_p50_ms": self._stage["ros"].summary()["latency_p50_ms"],
            "device": self._device, "model": self._model_desc,
        }  # fmt: skip
        if self._device == "cuda":
            import torch

            values["gpu_memory_allocated_mb"] = torch.cuda.memory_allocated() / 2**20
            values["gpu_memory_reserved_mb"] = torch.cuda.memory_reserved() / 2**20
        statuses.append(Status("node", level, "; ".join(notes) or "running", values))
        pub.publish(diagnostic_array([diagnostic_status(f"{name}: {s.name}", s.level, s.message, name, s.values)
                                      for s in [*statuses, *reports]], self.get_clock().now().to_msg()))

    def _config_error_text(self) -> str:
        return self._config_error

    def _state_label(self) -> str:
        try:
            return self._state_machine.current_state[1]
        except Exception:  # private API changed: still publish the rest
            return "unknown"

