"""The node's parameters: one table, used to declare, validate and document them.

Each entry gives the default, a description, a range or a set of choices, and
whether it can change at run time. ``read_only`` ones shape the node (model,
topics, QoS) and take effect when it is (re)configured: in managed mode
``cleanup`` + ``configure``, otherwise a restart. config/pose_node.yaml and the
parameter table of docs/node.md are generated from it (scripts/generate_params.py;
test/test_node_parts.py fails while they are stale), and the README's input table too.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, fields

from model.inference.config import COMPILE_MODES, ICP_MODES, PRECISIONS, InferenceOptions, PipelineConfig
from model.inference.publish import FROM_CHECKPOINT, PUBLISH_FILE, PublishThresholds
from model.inference.sequence import MODES, SequenceSettings
from model.inference.tracker import TrackConfig


@dataclass(frozen=True)
class Param:
    name: str
    default: bool | int | float | str
    description: str
    range: tuple[float, float] | None = None  # inclusive, for int and double
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    # the dataclass field this parameter sets: "pipeline.<field>" (PipelineConfig), "publish.<field>"
    # (PublishThresholds), "inference.<field>" (InferenceOptions) or "track.<field>" (TrackConfig); its default is
    # that field's default
    sets: str | None = None


_DATACLASSES = {
    "pipeline": PipelineConfig,
    "publish": PublishThresholds,
    "inference": InferenceOptions,
    "track": TrackConfig,
}


def _from(target: str, name: str, description: str, **kw) -> Param:
    """A parameter that sets dataclass field ``target`` ("pipeline.icp_iters"), with its default."""
    group, field = target.split(".")
    default = {f.name: f.default for f in fields(_DATACLASSES[group])}[field]
    return Param(name, default, description, sets=target, **kw)


PARAMS: tuple[Param, ...] = (
    # --- what the node is: read at configure
    Param(
        "managed",
        False,
        "lifecycle-managed mode: wait for configure/activate transitions instead of starting active",
        read_only=True,
    ),
    Param(
        "checkpoint",
        "",
        "checkpoint directory with pose.pt (and seg.pt); empty = the shipped checkpoints/demo",
        read_only=True,
    ),
    Param("device", "auto", "inference device", choices=("auto", "cpu", "cuda"), read_only=True),
    Param(
        "torch_threads",
        0,
        "CPU threads for torch; 0 = one fewer than the CPU cores (at least 1), so that the executor's callbacks and "
        "the middleware keep a core (docs/benchmarks.md)",
        range=(0, 256),
        read_only=True,
    ),
    Param(
        "warm_up",
        True,
        "configure: one detection of a made-up frame, so that the first frame does not pay the first calls' "
        "one-time costs (~0.9 s on 2 CPU cores); the background detector's process does the same",
        read_only=True,
    ),
    _from(
        "inference.precision",
        "precision",
        "network precision: fp32, or bf16 / fp16 autocast (fp16: CUDA only); voting, ICP and poses stay fp32",
        choices=tuple(PRECISIONS),
        read_only=True,
    ),
    _from("inference.channels_last", "channels_last", "run the networks' convolutions in NHWC layout", read_only=True),
    _from(
        "inference.compile",
        "compile",
        "torch.compile mode of the networks (reduce-overhead = CUDA graphs); the first "
        "frames of each batch size compile",
        choices=COMPILE_MODES,
        read_only=True,
    ),
    Param(
        "objects", "", "comma-separated object names to publish; empty = every object of the checkpoint", read_only=True
    ),
    Param(
        "rgb_topic",
        "rgb/image_rect_color",
        "colour image (sensor_msgs/Image); relative names resolve in the node's namespace (depth_image_proc's names)",
        read_only=True,
    ),
    Param(
        "depth_topic",
        "depth_registered/image_rect",
        "depth registered to the colour image: 16UC1 mm or 32FC1 m",
        read_only=True,
    ),
    Param(
        "camera_info_topic",
        "rgb/camera_info",
        "CameraInfo of the colour image; the latest one is used",
        read_only=True,
    ),
    Param(
        "use_external_mask", False, "take instances from mask_topic instead of the segmentation network", read_only=True
    ),
    Param(
        "mask_topic",
        "/segmentation/labels",
        "label image (mono8/mono16/16UC1): pixel value = BOP obj_id, "
        "0 = background; each connected region is one instance",
        read_only=True,
    ),
    Param("rectified", False, "use CameraInfo.P (image_rect) instead of K", read_only=True),
    # --- run-time tunables
    Param("sync_slop", 0.02, "approximate-time sync: largest stamp difference within a set [s]", range=(0.0, 1.0)),
    Param("sync_queue_size", 10, "approximate-time sync: messages kept per input", range=(1, 1000)),
    _from(
        "publish.max_sigma",
        "max_sigma",
        "publish a pose only when the chosen anchor's sigma is at most this",
        range=(0.0, 1.0),
    ),
    _from(
        "publish.min_inlier_ratio",
        "min_inlier_ratio",
        "publish a pose only when the voting inlier ratio is at least this",
        range=(0.0, 1.0),
    ),
    Param(
        "min_seg_score",
        FROM_CHECKPOINT,
        "publish a pose only when its segmented region's score (the mean probability "
        "of its class over the mask) is at least this; external masks score 1 (docs/node.md); "
        f"-1: the checkpoint's choice (its {PUBLISH_FILE}), else {PublishThresholds.min_seg_score}",
        range=(-1.0, 1.0),
        sets="publish.min_seg_score",
    ),
    Param(
        "min_confidence",
        FROM_CHECKPOINT,
        "publish a pose only when its confidence (the probability that it is right, "
        "from how the posed model fits the depth and the mask: the checkpoint's confidence.json, "
        "model/inference/confidence.py) is at least this; 0 = off, and a checkpoint without confidence.json needs 0; "
        f"-1: the checkpoint's choice (its {PUBLISH_FILE}), else {PublishThresholds.min_confidence}",
        range=(-1.0, 1.0),
        sets="publish.min_confidence",
    ),
    Param("warn_sigma", 0.15, "diagnostics: WARN for a published object whose sigma is above this", range=(0.0, 1.0)),
    Param(
        "warn_inlier_ratio",
        0.5,
        "diagnostics: WARN for a published object whose inlier ratio is below this",
        range=(0.0, 1.0),
    ),
    _from(
        "pipeline.min_points",
        "min_points",
        "skip instances with fewer mask pixels of valid depth",
        range=(4, 1_000_000),
    ),
    _from("pipeline.min_area", "min_area", "drop segmented regions smaller than this [px]", range=(1, 10_000_000)),
    _from(
        "pipeline.seg_min_conf",
        "seg_min_conf",
        "a class is an object of its segmented region when its pixels' mean probability "
        "reaches this; unsure patches join their neighbour (0 = every class is an object)",
        range=(0.0, 1.0),
    ),
    Param("max_instances", 20, "most instances per frame (highest segmentation score first)", range=(1, 1000)),
    _from(
        "pipeline.vote_hyps_per_round", "vote_hyps_per_round", "RANSAC centre hypotheses per round", range=(1, 65536)
    ),
    _from(
        "pipeline.vote_max_rounds",
        "vote_max_rounds",
        "RANSAC rounds at most (early stop on a stable centre)",
        range=(1, 1000),
    ),
    _from(
        "pipeline.vote_inlier_threshold",
        "vote_inlier_threshold",
        "cosine between a point's vector and the direction to the centre for it to count as an inlier",
        range=(0.0, 1.0),
    ),
    _from(
        "pipeline.verify_top_k",
        "verify_top_k",
        "ICP from each of the k lowest-sigma anchors and keep the best depth fit "
        "(docs/refine.md); 0 = the lowest sigma alone, as in the paper",
        range=(0, 60),
    ),
    _from(
        "pipeline.depth_gate",
        "depth_gate",
        "drop mask pixels whose depth is farther than this many object diameters from the "
        "mask's median depth (a mask bleeding onto the table or a neighbour); 0 = off",
        range=(0.0, 10.0),
    ),
    _from(
        "pipeline.size_gate",
        "size_gate",
        "skip a segmented region whose points spread wider across the view than this many "
        "object diameters (a patch of floor or a larger distractor named as the object; docs/robustness.md); "
        "0 = off",
        range=(0.0, 100.0),
    ),
    _from("pipeline.icp_iters", "icp_iters", "ICP steps per hypothesis (0 = none)", range=(0, 100)),
    _from(
        "pipeline.icp_mode",
        "icp_mode",
        "ICP and verification: point-to-plane on the model's surface normals, scored "
        "against the surface, or point-to-point, scored against the points (docs/refine.md)",
        choices=ICP_MODES,
    ),
    _from(
        "pipeline.twin_steps",
        "twin_steps",
        "verification: the kept pose turned by 360/n degree steps about each of the model's "
        "principal axes makes 3 (n-1) twin hypotheses, which compete with it (docs/refine.md); 0 = off",
        range=(0, 36),
    ),
    _from(
        "pipeline.twin_keep",
        "twin_keep",
        "verification: only the k twins that fit best as they are get ICP (0 = all of them: "
        "about 1.4x the refinement's CPU time at twin_steps 8)",
        range=(0, 105),
    ),
    _from(
        "pipeline.polish_iters",
        "polish_iters",
        "more ICP steps for the kept hypothesis only (docs/refine.md; 0 = none)",
        range=(0, 100),
    ),
    _from(
        "pipeline.free_space_weight",
        "free_space_weight",
        "verification: add this x refine_trunc x the fraction of model points a "
        "hypothesis puts in front of the observed depth (surface where the camera saw through; "
        "docs/refine.md); 0 = the depth fit alone",
        range=(0.0, 100.0),
    ),
    _from(
        "pipeline.free_space_tol",
        "free_space_tol",
        "free-space test: a model point counts when the observed depth is more than this behind it [m]",
        range=(0.0, 0.5),
    ),
    _from(
        "pipeline.free_space_margin_px",
        "free_space_margin_px",
        "free-space test: read the nearest depth within this many pixels (a right "
        "pose's rim, a few pixels off, does not see the background)",
        range=(0, 50),
    ),
    _from(
        "pipeline.support_weight",
        "support_weight",
        "verification: add this x refine_trunc x the fraction of model points a hypothesis puts more than "
        "support_tol under the support plane (the depth's dominant plane), for an instance standing on it: "
        "nothing goes through the table (docs/refine.md); 0 = off",
        range=(0.0, 100.0),
    ),
    _from(
        "pipeline.support_tol",
        "support_tol",
        "support test: a model point counts when it lies more than this under the support plane [m]",
        range=(0.0, 0.5),
    ),
    _from(
        "pipeline.refine_trunc",
        "refine_trunc",
        "ICP / fit: observed points farther than this from the model are ignored [m]",
        range=(0.001, 0.5),
    ),
    Param(
        "max_image_pixels",
        4096 * 4096,
        "reject larger images (width x height) as they arrive, before they "
        'are queued or decoded (docs/node.md, "Bounded cost per frame")',
        range=(1, 1 << 30),
    ),
    Param(
        "max_depth_m",
        10.0,
        "depth farther than this [m], and nearer than 1 mm, negative or not finite, is invalid (0) in every "
        "stage, the frames with such measured depth counted as frames_depth_out_of_range",
        range=(0.01, 1000.0),
    ),
    Param(
        "min_valid_depth_fraction",
        0.1,
        "refuse a depth image as it arrives when fewer than this fraction of its pixels (and fewer than "
        "min_points) hold valid depth (no_valid_depth): nothing to estimate on, and what random or byte-swapped "
        "data looks like (1-3% valid); 0 = min_points alone",
        range=(0.0, 1.0),
    ),
    _from(
        "pipeline.max_working_pixels",
        "max_working_pixels",
        "larger frames are scaled down to this many pixels after decoding "
        "(colour area-averaged, depth nearest, K scaled), and the segmentation network's input is at most this "
        "large: the time and memory of a frame have a ceiling whatever the camera sends",
        range=(4096, 1 << 26),
    ),
    Param(
        "max_age_ms",
        1000.0,
        "drop a synchronised frame whose header stamp is older than this by the node's "
        "clock when the worker takes it, counted as frames_too_old; needs the camera's clock in step with the "
        "node's (or use_sim_time); 0 = off",
        range=(0.0, 3_600_000.0),
    ),
    Param(
        "stale_after_s",
        2.0,
        '/diagnostics: WARN "no input", naming the silent topics, when no synchronised '
        "frame arrived for this long while active; object statuses then stop repeating the last frame",
        range=(0.1, 3600.0),
    ),
    Param(
        "mode",
        "track",
        "track: after a detection, follow the published instances on each new frame by ICP from their last poses "
        "(no networks; the whole pipeline again when a track is lost, on ~/reset and every redetect_period_s); "
        "detect: the whole pipeline on every frame",
        choices=MODES,
    ),
    Param(
        "redetect_period_s",
        2.0,
        "mode track: detect again this long [s] after the last detection (by the frames' stamps, from the first "
        "frame after it, or after its result merged), to find objects that came into view and to correct the tracks",
        range=(0.05, 3600.0),
    ),
    Param(
        "redetect_unpublished_period_s",
        0.5,
        "mode track: when the last detection left an instance of a published object unpublished (below the "
        "thresholds: no track follows it), detect again this long [s] after it instead of redetect_period_s (the "
        "still gate applies as to redetect_period_s, but for redetect_unpublished_tries); redetect_period_s or "
        "more: every redetect_period_s",
        range=(0.05, 3600.0),
    ),
    Param(
        "redetect_unpublished_tries",
        3,
        "mode track: while detections leave an instance unpublished, this many of them in a row come after "
        "redetect_unpublished_period_s even on a still view (each image's noise differs, and a later one may pose "
        "it); after them the still gate applies (redetect_still_period_s); 0: to every one",
        range=(0, 1000),
    ),
    Param(
        "redetect_still_period_s",
        10.0,
        "mode track: while nothing changed since the period began (every held track within 1 cm and 15 deg of "
        "where it was, the depth outside their boxes within 2 cm + 1 cm per metre), a re-detection waits this long "
        "[s] instead of redetect_period_s; redetect_period_s or less: every redetect_period_s (docs/tracking.md)",
        range=(0.05, 3600.0),
    ),
    Param(
        "redetect_untracked_only",
        True,
        "mode track: a re-detection poses only the instances that no held track explains (its object, boxes "
        "overlapping by IoU >= 0.5); the tracks it explains go on as they are. false: every instance posed again, "
        "each track kept or corrected by its detection (docs/tracking.md)",
    ),
    Param(
        "background_detection",
        False,
        "mode track: re-detections run beside the tracks (detector_process), so the frame path does not wait for "
        "them; a finished one is merged into the tracks on a later frame; false: on the frame path, which drops "
        "the frames that arrive meanwhile (docs/tracking.md)",
    ),
    Param(
        "detector_process",
        True,
        "background_detection: the detector runs in a child process (its own interpreter, which holds no lock the "
        "tracks need, and a second copy of the networks in memory); false: on a thread of the node's process",
    ),
    _from("track.icp_iters", "track_icp_iters", "mode track: ICP steps per tracked instance and frame", range=(1, 50)),
    _from(
        "track.max_residual",
        "track_max_residual",
        "mode track: a track is lost when its depth points lie farther than this from the posed model's surface, "
        "on average [m]",
        range=(0.0005, 0.1),
    ),
    _from(
        "track.normal_gate_deg",
        "track_normal_gate_deg",
        "mode track: ICP pairs an observed point with a model point only where the depth's surface normal there "
        "turns less than this from the model's [deg] (the floor beside a flat object does not pull it along the "
        "floor); 0: every pair within the gate",
        range=(0.0, 90.0),
    ),
    _from(
        "track.min_inlier_fraction",
        "track_min_inlier_fraction",
        "mode track: a track is lost when the posed model explains less than this fraction of the depth points "
        "around it",
        range=(0.0, 1.0),
    ),
    _from(
        "pipeline.hypotheses_per_detection",
        "hypotheses_per_detection",
        "poses per instance in ~/detections: the kept one, then the next-best verified ones (other anchors and "
        "twins) that turn at least 20 degrees from each kept one and are no symmetry of it, each scored by its "
        "confidence; for a planner's second try when the first pose is ambiguous",
        range=(1, 20),
    ),
    _from(
        "pipeline.depth_proposals",
        "depth_proposals",
        "detection: regions of the depth above the support plane, split at depth jumps, that no segmentation "
        "instance covers join its instances as proposals (what it missed, or cut up and mislabelled), and "
        "detections of one object are kept once; needs a confidence fitted for them (rgbd-pose calibrate --param "
        "depth_proposals=true) and its own publish thresholds; off: on held-out splits it gains under strong shift, "
        'loses a little under mild shift and costs 1.2-1.6x a detection (docs/robustness.md, "Depth proposals")',
    ),
    _from(
        "pipeline.depth_proposal_classes",
        "depth_proposal_classes",
        "detection, with depth_proposals: such a region is posed as each of its this many most probable objects "
        "(a quick verification each) and the surest pose kept, scored by how sure the segmentation is that an "
        "object is there; 1: only its most probable object, when at least seg_min_conf",
        range=(1, 8),
    ),
    _from(
        "pipeline.depth_proposal_min_objectness",
        "depth_proposal_min_objectness",
        "detection, with depth_proposal_classes > 1: pose such a region only when the segmentation thinks it at "
        "least this likely an object (1 - its mean background probability; a distractor or the floor costs no "
        "estimate); a pose under min_seg_score is not published anyway",
        range=(0.0, 1.0),
    ),
    _from(
        "pipeline.instance_classes",
        "instance_classes",
        "detection: a segmentation instance scored under instance_classes_below is posed as the object it names "
        "and as its next most probable ones, this many in all (by mean probability over its mask, which scores "
        "each; a quick verification each), and the surest pose kept; 1: only the object it names",
        range=(1, 8),
    ),
    _from(
        "pipeline.instance_classes_below",
        "instance_classes_below",
        "detection, with instance_classes > 1: only instances whose segmentation score is under this are posed as "
        "their other probable objects too (1: every instance)",
        range=(0.0, 1.0),
    ),
    Param(
        "id_gate",
        0.5,
        "instance ids: a published instance continues the last frames' instance of its object whose centre is "
        "within this many object diameters; ~/<object>/pose follows one id while it is published",
        range=(0.0, 10.0),
    ),
    Param(
        "id_grace_s",
        1.0,
        "instance ids: an instance missing from the processed frames for longer than this [s] is forgotten (it "
        "comes back with a new id); a gap between two processed frames does not count",
        range=(0.0, 3600.0),
    ),
    Param(
        "trigger_mode",
        False,
        "on demand: process only the frames that ~/estimate (std_srvs/Trigger) calls ask for, the next "
        "synchronised one after each call; false = every frame, and a call answers with the next one",
    ),
    Param(
        "trigger_timeout_s",
        5.0,
        "how long an ~/estimate call waits for the next synchronised frame to be processed",
        range=(0.1, 600.0),
    ),
    Param(
        "publish_tf",
        False,
        "broadcast each published instance on /tf: parent = the image's optical frame, child = "
        "<tf_prefix><object>_<instance id>",
        read_only=True,
    ),
    Param(
        "tf_prefix",
        "rgbd_pose/",
        "the /tf child frames' prefix (letters, digits, _ and /, not starting with /)",
        read_only=True,
    ),
    Param("publish_markers", False, "publish ~/markers (MarkerArray of the meshes at their poses)"),
    Param("publish_debug", False, "publish ~/debug_image (projected model points and axes)"),
    Param("diagnostics_period", 1.0, "seconds between /diagnostics messages", range=(0.05, 60.0)),
    Param("latency_window", 100, "frames in the rate / latency window of the diagnostics", range=(2, 100_000)),
)

BY_NAME = {p.name: p for p in PARAMS}
_FRAME_PREFIX = re.compile(r"([A-Za-z0-9_][A-Za-z0-9_/]*)?")

# the node's inputs: (key, parameter of its topic, message type, what it carries)
INPUTS = (
    ("rgb", "rgb_topic", "sensor_msgs/Image", "rgb8, bgr8, rgba8, bgra8; mono8, mono16 as grey"),
    ("depth", "depth_topic", "sensor_msgs/Image", "16UC1 [mm] or 32FC1 [m], registered to rgb"),
    ("camera_info", "camera_info_topic", "sensor_msgs/CameraInfo", "the latest one is used"),
    (
        "mask",
        "mask_topic",
        "sensor_msgs/Image",
        "with use_external_mask: mono8/mono16/16UC1, pixel = BOP obj_id, 0 = background",
    ),
)


# a RealSense driver's names (realsense2_camera, align_depth.enable:=true): the launch file's topic defaults
# (test/test_launch.py keeps them equal) and what the bag tools write and read
REALSENSE_TOPICS = {
    "rgb": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "mask": "/segmentation/labels",
}


def default_topics() -> dict[str, str]:
    """The default input topics by key (rgb, depth, camera_info, mask): this table's, and nowhere else's."""
    return {key: BY_NAME[param].default for key, param, _, _ in INPUTS}


def topics_table() -> str:
    """The README's table of inputs."""
    rows = ["| Input | Parameter | Default topic | Type | Content |", "|---|---|---|---|---|"]
    rows += [
        f"| {key} | `{param}` | `{BY_NAME[param].default}` | `{kind}` | {what} |" for key, param, kind, what in INPUTS
    ]
    return "\n".join(rows)


def param_type_name(p: Param) -> str:
    return {bool: "bool", int: "int", float: "double", str: "string"}[type(p.default)]


def check_value(name: str, value) -> str | None:
    """None when ``value`` is acceptable for parameter ``name``, else the reason (for SetParametersResult)."""
    p = BY_NAME.get(name)
    if p is None:
        return None  # not ours (e.g. use_sim_time)
    want = type(p.default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        return f"{name} is a double: write {value}.0, not {value}"
    if not isinstance(value, want) or (want is int and isinstance(value, bool)):
        return f"{name} must be a {param_type_name(p)}, got {type(value).__name__} {value!r}"
    if p.range is not None and not (p.range[0] <= value <= p.range[1]):
        return f"{name}={value!r} is outside [{p.range[0]}, {p.range[1]}]"
    if p.choices is not None and value not in p.choices:
        return f"{name}={value!r} is not one of {', '.join(p.choices)}"
    if p.default == FROM_CHECKPOINT and p.sets and value < 0 and value != FROM_CHECKPOINT:
        return f"{name}={value!r}: give a value in [0, {p.range[1]}], or {FROM_CHECKPOINT} for the checkpoint's choice"
    if name == "tf_prefix" and not _FRAME_PREFIX.fullmatch(value):
        return f"tf_prefix={value!r}: a frame id prefix takes letters, digits, _ and /, and does not start with /"
    return None


def markdown_table() -> str:
    """The parameter table of docs/node.md."""
    rows = ["| Parameter | Type | Default | Range / choices | Run time | Description |", "|---|---|---|---|---|---|"]
    for p in PARAMS:
        rng = ", ".join(p.choices) if p.choices else (f"{p.range[0]} .. {p.range[1]}" if p.range else "")
        default = (
            f'"{p.default}"'
            if isinstance(p.default, str)
            else str(p.default).lower()
            if isinstance(p.default, bool)
            else str(p.default)
        )
        rows.append(
            f"| `{p.name}` | {param_type_name(p)} | `{default}` | {rng} | "
            f"{'no' if p.read_only else 'yes'} | {p.description} |"
        )
    return "\n".join(rows)


PARAMS_YAML_HEADER = """\
# Parameters of rgbd_pose's pose_node, every one at its default (docs/node.md, "Parameters", has
# types and ranges). Generated from pose_node/params.py by scripts/generate_params.py: edit the
# table there, not this file.
#   ros2 run rgbd_pose pose_node --ros-args --params-file config/pose_node.yaml
# The section is "/**" (any node name), like -p, so -p given after --params-file wins
# and a renamed node (-r __node:=left_pose) still reads it. A "pose_node:" section
# would beat every -p override.
"""


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a YAML double-quoted scalar
    text = repr(v)
    if isinstance(v, float) and "." not in text and "e" in text:  # 1e-05: YAML 1.1 reads a float only as 1.0e-05
        text = text.replace("e", ".0e")
    return text


def params_yaml() -> str:
    """config/pose_node.yaml: every parameter at its default, its description as the comment above it."""
    lines = [PARAMS_YAML_HEADER.rstrip("\n"), "/**:", "  ros__parameters:"]
    for p in PARAMS:
        lines.append(f"    # {p.description}{' (read at configure)' if p.read_only else ''}")
        lines.append(f"    {p.name}: {_yaml_value(p.default)}")
    return "\n".join(lines) + "\n"


def default_params(overrides: dict | None = None) -> Callable[[str], object]:
    """A parameter getter with pose_node's defaults, ``overrides`` (name -> value) applied and checked."""
    values = {p.name: p.default for p in PARAMS}
    for k, v in (overrides or {}).items():
        if k not in values:
            raise ValueError(f"unknown pose_node parameter {k!r}")
        if isinstance(values[k], float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if type(v) is not type(values[k]):
            raise ValueError(f"parameter {k!r}: expected a {type(values[k]).__name__}, got {v!r}")
        reason = check_value(k, v)
        if reason:
            raise ValueError(f"parameter {reason}")
        values[k] = v
    return values.__getitem__


def _dataclass_from(group: str, get):
    cls = _DATACLASSES[group]
    return cls(**{p.sets.split(".")[1]: get(p.name) for p in PARAMS if p.sets and p.sets.split(".")[0] == group})


def track_config(get) -> TrackConfig:
    """The TrackConfig of parameter getter ``get``."""
    return _dataclass_from("track", get)


def pipeline_config(get) -> PipelineConfig:
    """The PipelineConfig of parameter getter ``get``: every parameter that sets one of its fields."""
    return _dataclass_from("pipeline", get)


def publish_thresholds(get, chosen: dict | None = None) -> PublishThresholds:
    """The PublishThresholds of parameter getter ``get``, a ``FROM_CHECKPOINT`` (-1) one taken from
    ``chosen`` (the checkpoint's ``read_chosen_thresholds``; none: the PublishThresholds default)."""
    return _dataclass_from("publish", get).with_chosen(chosen or {})


def inference_options(get) -> InferenceOptions:
    return _dataclass_from("inference", get)


def sequence_settings(get, chosen: dict | None = None) -> SequenceSettings:
    """The SequenceSettings (model/inference/sequence.py) of parameter getter ``get``; ``chosen``: as for
    ``publish_thresholds``."""
    return SequenceSettings(
        mode=get("mode"),
        redetect_period_s=get("redetect_period_s"),
        id_gate=get("id_gate"),
        id_grace_s=get("id_grace_s"),
        max_instances=get("max_instances"),
        redetect_untracked_only=get("redetect_untracked_only"),
        redetect_still_period_s=get("redetect_still_period_s"),
        redetect_unpublished_period_s=get("redetect_unpublished_period_s"),
        redetect_unpublished_tries=get("redetect_unpublished_tries"),
        track=track_config(get),
        pipeline=pipeline_config(get),
        publish=publish_thresholds(get, chosen),
    )
