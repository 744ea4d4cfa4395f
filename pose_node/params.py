"""The node's parameters: one table, used to declare, validate and document them.

Each entry gives the default, a description, a range or a set of choices, and
whether it can change at run time. ``read_only`` ones shape the node (model,
topics, QoS) and take effect when it is (re)configured: in managed mode
``cleanup`` + ``configure``, otherwise a restart. The README's parameter table
is checked against this one by test/test_node_params.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Param:
    name: str
    default: bool | int | float | str
    description: str
    range: tuple[float, float] | None = None  # inclusive, for int and double
    choices: tuple[str, ...] | None = None
    read_only: bool = False


PARAMS: tuple[Param, ...] = (
    # --- what the node is: read at configure
    Param("managed", False, "lifecycle-managed mode: wait for configure/activate transitions instead of "
          "starting active", read_only=True),
    Param("checkpoint", "", "checkpoint directory with pose.pt (and seg.pt); empty = the shipped "
          "checkpoints/demo", read_only=True),
    Param("device", "auto", "inference device", choices=("auto", "cpu", "cuda"), read_only=True),
    Param("torch_threads", 0, "CPU threads for torch; 0 = torch's default", range=(0, 256), read_only=True),
    Param("precision", "fp32", "network precision: fp32, or bf16 / fp16 autocast (fp16: CUDA only); voting, "
          "ICP and poses stay fp32", choices=("fp32", "bf16", "fp16"), read_only=True),
    Param("channels_last", False, "run the networks' convolutions in NHWC layout", read_only=True),
    Param("compile", "none", "torch.compile mode of the networks (reduce-overhead = CUDA graphs); the first "
          "frames of each batch size compile", choices=("none", "default", "reduce-overhead", "max-autotune"),
          read_only=True),
    Param("objects", "", "comma-separated object names to publish; empty = every object of the checkpoint",
          read_only=True),
    Param("rgb_topic", "/camera/color/image_raw", "colour image (sensor_msgs/Image)", read_only=True),
    Param("depth_topic", "/camera/aligned_depth_to_color/image_raw",
          "depth registered to the colour image: 16UC1 mm or 32FC1 m", read_only=True),
    Param("camera_info_topic", "/camera/color/camera_info", "CameraInfo of the colour image; the latest "
          "one is used", read_only=True),
    Param("use_external_mask", False, "take instances from mask_topic instead of the segmentation network",
          read_only=True),
    Param("mask_topic", "/segmentation/labels", "label image (mono8/mono16/16UC1): pixel value = BOP obj_id, "
          "0 = background; each connected region is one instance", read_only=True),
    Param("rectified", False, "use CameraInfo.P (image_rect) instead of K", read_only=True),
    Param("qos_reliability", "best_effort", "input QoS reliability (sensor data: best_effort)",
          choices=("best_effort", "reliable"), read_only=True),
    Param("qos_depth", 5, "input QoS history depth", range=(1, 1000), read_only=True),
    # --- run-time tunables
    Param("sync_slop", 0.02, "approximate-time sync: largest stamp difference within a set [s]",
          range=(0.0, 1.0)),
    Param("sync_queue_size", 10, "approximate-time sync: messages kept per input", range=(1, 1000)),
    Param("max_sigma", 0.5, "publish a pose only when the chosen anchor's sigma is at most this",
          range=(0.0, 1.0)),
    Param("min_inlier_ratio", 0.2, "publish a pose only when the voting inlier ratio is at least this",
          range=(0.0, 1.0)),
    Param("min_seg_score", 0.6, "publish a pose only when its segmented region's score (the mean probability "
          "of its class over the mask) is at least this; external masks score 1 (docs/node.md)", range=(0.0, 1.0)),
    Param("min_confidence", 0.5, "publish a pose only when its confidence (the probability that it is right, "
          "from how the posed model fits the depth and the mask: the checkpoint's confidence.json, "
          "model/confidence.py) is at least this; 0 = off, and a checkpoint without confidence.json needs 0",
          range=(0.0, 1.0)),
    Param("warn_sigma", 0.15, "diagnostics: WARN for a published object whose sigma is above this",
          range=(0.0, 1.0)),
    Param("warn_inlier_ratio", 0.5, "diagnostics: WARN for a published object whose inlier ratio is below this",
          range=(0.0, 1.0)),
    Param("min_points", 30, "skip instances with fewer mask pixels of valid depth", range=(4, 1_000_000)),
    Param("min_area", 100, "drop segmented regions smaller than this [px]", range=(1, 10_000_000)),
    Param("seg_min_conf", 0.35, "a class is an object of its segmented region when its pixels' mean probability "
          "reaches this; unsure patches join their neighbour (0 = every class is an object)", range=(0.0, 1.0)),
    Param("max_instances", 20, "most instances per frame (highest segmentation score first)", range=(1, 1000)),
    Param("vote_hyps_per_round", 128, "RANSAC centre hypotheses per round", range=(1, 65536)),
    Param("vote_max_rounds", 20, "RANSAC rounds at most (early stop on a stable centre)", range=(1, 1000)),
    Param("vote_inlier_threshold", 0.99, "cosine between a point's vector and the direction to the centre "
          "for it to count as an inlier", range=(0.0, 1.0)),
    Param("verify_top_k", 10, "ICP from each of the k lowest-sigma anchors and keep the best depth fit "
          "(docs/refine.md); 0 = the lowest sigma alone, as in the paper (with icp_iters 0 too, the demo "
          "checkpoint on predicted masks drops from 88% to 69% mean ADD(-S): docs/training.md)", range=(0, 60)),
    Param("depth_gate", 0.5, "drop mask pixels whose depth is farther than this many object diameters from the "
          "mask's median depth (a mask bleeding onto the table or a neighbour); 0 = off", range=(0.0, 10.0)),
    Param("size_gate", 1.5, "skip a segmented region whose points spread wider across the view than this many "
          "object diameters (a patch of floor or a larger distractor named as the object; docs/robustness.md); "
          "0 = off", range=(0.0, 100.0)),
    Param("icp_iters", 5, "ICP steps per hypothesis (0 = none)", range=(0, 100)),
    Param("icp_mode", "plane", "ICP and verification: point-to-plane on the model's surface normals, scored "
          "against the surface, or point-to-point, scored against the points (docs/refine.md)",
          choices=("plane", "point")),
    Param("twin_steps", 8, "verification: the kept pose turned by 360/n degree steps about each of the model's "
          "principal axes makes 3 (n-1) twin hypotheses, which compete with it (docs/refine.md); 0 = off",
          range=(0, 36)),
    Param("twin_keep", 4, "verification: only the k twins that fit best as they are get ICP (0 = all of them: "
          "about 1.4x the refinement's CPU time at twin_steps 8)", range=(0, 105)),
    Param("polish_iters", 10, "more ICP steps for the kept hypothesis only (docs/refine.md; 0 = none)",
          range=(0, 100)),
    Param("free_space_weight", 1.0, "verification: add this x refine_trunc x the fraction of model points a "
          "hypothesis puts in front of the observed depth (surface where the camera saw through; "
          "docs/refine.md); 0 = the depth fit alone", range=(0.0, 100.0)),
    Param("free_space_tol", 0.01, "free-space test: a model point counts when the observed depth is more than "
          "this behind it [m]", range=(0.0, 0.5)),
    Param("free_space_margin_px", 4, "free-space test: read the nearest depth within this many pixels (a right "
          "pose's rim, a few pixels off, does not see the background)", range=(0, 50)),
    Param("refine_trunc", 0.02, "ICP / fit: observed points farther than this from the model are ignored [m]",
          range=(0.001, 0.5)),
    Param("max_image_pixels", 4096 * 4096, "reject larger images (width x height) as they arrive, before they "
          "are queued or decoded (docs/node.md, \"Bounded cost per frame\")", range=(1, 1 << 30)),
    Param("max_working_pixels", 1280 * 960, "larger frames are scaled down to this many pixels after decoding "
          "(colour area-averaged, depth nearest, K scaled), and the segmentation network's input is at most this "
          "large: the time and memory of a frame have a ceiling whatever the camera sends", range=(4096, 1 << 26)),
    Param("max_age_ms", 1000.0, "drop a synchronised frame whose header stamp is older than this by the node's "
          "clock when the worker takes it, counted as frames_too_old; needs the camera's clock in step with the "
          "node's (or use_sim_time); 0 = off", range=(0.0, 3_600_000.0)),
    Param("stale_after_s", 2.0, "/diagnostics: WARN \"no input\", naming the silent topics, when no synchronised "
          "frame arrived for this long while active; object statuses then stop repeating the last frame",
          range=(0.1, 3600.0)),
    Param("publish_markers", False, "publish ~/markers (MarkerArray of the meshes at their poses)"),
    Param("publish_debug", False, "publish ~/debug_image (projected model points and axes)"),
    Param("diagnostics_period", 1.0, "seconds between /diagnostics messages", range=(0.05, 60.0)),
    Param("latency_window", 100, "frames in the rate / latency window of the diagnostics", range=(2, 100_000)),
)

BY_NAME = {p.name: p for p in PARAMS}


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
    return None


def markdown_table() -> str:
    """The README's parameter table."""
    rows = ["| Parameter | Type | Default | Range / choices | Run time | Description |", "|---|---|---|---|---|---|"]
    for p in PARAMS:
        rng = ", ".join(p.choices) if p.choices else (f"{p.range[0]} .. {p.range[1]}" if p.range else "")
        default = f'"{p.default}"' if isinstance(p.default, str) else str(p.default).lower() \
            if isinstance(p.default, bool) else str(p.default)  # fmt: skip
        rows.append(f"| `{p.name}` | {param_type_name(p)} | `{default}` | {rng} | "
                    f"{'no' if p.read_only else 'yes'} | {p.description} |")  # fmt: skip
    return "\n".join(rows)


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


def pipeline_config(get):
    from model.pipeline import PipelineConfig

    return PipelineConfig(min_area=get("min_area"), min_points=get("min_points"),
                          hyps_per_round=get("vote_hyps_per_round"), max_rounds=get("vote_max_rounds"),
                          inlier_threshold=get("vote_inlier_threshold"), verify_top_k=get("verify_top_k"),
                          icp_iters=get("icp_iters"), refine_trunc=get("refine_trunc"),
                          depth_gate=get("depth_gate"), size_gate=get("size_gate"), seg_min_conf=get("seg_min_conf"),
                          free_space_weight=get("free_space_weight"), free_space_tol=get("free_space_tol"),
                          free_space_margin_px=get("free_space_margin_px"),
                          polish_iters=get("polish_iters"), icp_mode=get("icp_mode"),
                          twin_steps=get("twin_steps"), twin_keep=get("twin_keep"),
                          max_seg_pixels=get("max_working_pixels"))  # fmt: skip


def publish_thresholds(get):
    from model.pipeline import PublishThresholds

    return PublishThresholds(max_sigma=get("max_sigma"), min_inlier_ratio=get("min_inlier_ratio"),
                             min_seg_score=get("min_seg_score"), min_confidence=get("min_confidence"))  # fmt: skip


def inference_options(get):
    from model.pipeline import InferenceOptions

    return InferenceOptions(precision=get("precision"), channels_last=get("channels_last"), compile=get("compile"))
