"""Malformed input against a pose_node process: do bad message sets cost good frames?

A camera stream at a fixed rate (default 20 Hz, one static synthetic scene) goes to a ``pose_node``
process over loopback DDS (``stream.NodeProcess``). In a fuzzed phase some of the sets (every other, or
39 of 40) carry one or two mutations of :data:`MUTATIONS`: Image or depth encodings (valid ones such as
bgr8 or mono8 among them), step, width or height, truncated, empty or random data, big-endian flags,
32FC1 depth that is all NaN, all inf, zero, negative or 1e9 m, CameraInfo with K of zeros, NaN, inf or
1e12, odd sizes or unknown distortion models, random stamps, frame_ids of up to 300 characters. A control
phase sends every set valid. Per phase: the unmutated ("good") sets sent and how many of them the node
answered (a ``~/detections`` message with their stamp); for the run: the node's log (tracebacks, numpy
warnings) and its RSS. Used by the test (test/test_bad_input.py) and the benchmark (:func:`bench_bad_input`).
"""

from __future__ import annotations

import array
import copy
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

_YEAR_NS = 365 * 86400 * 1_000_000_000
_NUMPY_WARNING = re.compile(r"RuntimeWarning|overflow encountered|invalid value encountered|divide by zero")


@dataclass
class BadSet:
    """One message set to publish: rgb, depth, CameraInfo, and what was done to it (empty = good)."""

    rgb: object
    depth: object
    info: object
    mutations: tuple[str, ...] = ()
    stamp_offsets_ns: tuple[int, int, int] = (0, 0, 0)  # added to the publish stamp of rgb, depth, info

    @property
    def good(self) -> bool:
        return not self.mutations

    @property
    def answerable(self) -> bool:
        """Whether the node should answer it: unmutated, a valid variant, or only its CameraInfo bad."""
        return all(m in VALID_VARIANTS or m in INFO_FAULTS for m in self.mutations)

    @property
    def malformed(self) -> bool:
        """Whether the node must refuse it: a MALFORMED mutation and no CONTENT_FAULTS one (those may pass)."""
        return any(m in MALFORMED for m in self.mutations) and not any(m in CONTENT_FAULTS for m in self.mutations)


def _image_copy(msg):
    out = copy.copy(msg)
    out.header = copy.deepcopy(msg.header)
    out.data = array.array("B", msg.data)
    return out


def _depth_values(depth, value: float):
    """A 32FC1 depth image of the same size with every pixel ``value``."""
    from msg_adapters import numpy_to_image

    arr = np.full((int(depth.height), int(depth.width)), value, np.float32)
    return numpy_to_image(arr, "32FC1", depth.header)


def _random_bytes(rng, n: int) -> array.array:
    return array.array("B", rng.integers(0, 256, n, dtype=np.uint8).tobytes())


def _m_rgb_encoding(s, rng):
    s.rgb.encoding = str(rng.choice(["yuv422", "8UC3", "", "RGB8", "bayer_rggb8", "rgba8", "32FC1", "16UC1"]))


def _m_rgb_encoding_valid(s, rng):
    """Another encoding the same bytes are a valid image in: channels swapped, or grey with row padding."""
    s.rgb.encoding = str(rng.choice(["bgr8", "mono8", "mono16"]))


def _m_depth_encoding(s, rng):
    s.depth.encoding = str(rng.choice(["mono8", "rgb8", "32FC3", "", "8UC1", "64FC1", "mono16"]))


def _m_depth_as_16uc1(s, rng):
    """32FC1 bytes labelled 16UC1: a well-formed image (rows padded to twice their width) of meaningless values."""
    s.depth.encoding = "16UC1"
    if rng.random() < 0.5:
        s.depth.is_bigendian = 1 - int(s.depth.is_bigendian)


def _m_step(s, rng):
    img = s.rgb if rng.random() < 0.5 else s.depth
    img.step = int(rng.choice([0, 1, int(img.step) - 1, int(img.step) + 4, int(img.step) * 2]))


def _m_size(s, rng):
    img = s.rgb if rng.random() < 0.5 else s.depth
    if rng.random() < 0.5:
        img.width = int(rng.choice([0, int(img.width) - 1, int(img.width) + 1, 100_000]))
    else:
        img.height = int(rng.choice([0, int(img.height) - 1, int(img.height) + 1, 100_000]))


def _m_truncated(s, rng):
    img = s.rgb if rng.random() < 0.5 else s.depth
    img.data = img.data[: int(rng.integers(0, max(1, len(img.data))))]


def _m_empty(s, rng):
    (s.rgb if rng.random() < 0.5 else s.depth).data = array.array("B")


def _m_random_bytes(s, rng):
    """Random bytes: of another length in either image, or depth of the right length (a few % valid values)."""
    img = s.rgb if rng.random() < 0.5 else s.depth
    n = int(rng.integers(0, 2 * len(img.data) + 1))
    if img is s.depth and rng.random() < 0.5:
        n = len(img.data)
    elif n == len(img.data):
        n += 1
    img.data = _random_bytes(rng, n)


def _m_random_rgb(s, rng):
    """Random colour bytes of the right length: a valid (if meaningless) image."""
    s.rgb.data = _random_bytes(rng, len(s.rgb.data))


def _m_bigendian(s, rng):
    s.depth.is_bigendian = 1 - int(s.depth.is_bigendian)  # 32FC1 read byte-swapped: ~1% valid values


def _m_rgb_bigendian(s, rng):
    s.rgb.is_bigendian = 1 - int(s.rgb.is_bigendian)  # no multi-byte elements: the same image


def _m_depth_nan(s, rng):
    s.depth = _depth_values(s.depth, np.nan)


def _m_depth_inf(s, rng):
    s.depth = _depth_values(s.depth, np.inf if rng.random() < 0.5 else -np.inf)


def _m_depth_zero(s, rng):
    s.depth = _depth_values(s.depth, 0.0)


def _m_depth_negative(s, rng):
    s.depth = _depth_values(s.depth, -float(rng.uniform(0.1, 5.0)))


def _m_depth_huge(s, rng):
    s.depth = _depth_values(s.depth, 1e9)


def _m_k(s, rng, value):
    k = list(s.info.k)
    if rng.random() < 0.5:
        k = [value] * 9
    else:
        for i in rng.choice([0, 2, 4, 5], size=int(rng.integers(1, 3)), replace=False):
            k[int(i)] = value
    s.info.k = k


def _m_k_zero(s, rng):
    _m_k(s, rng, 0.0)


def _m_k_nan(s, rng):
    _m_k(s, rng, float("nan"))


def _m_k_inf(s, rng):
    _m_k(s, rng, float("inf"))


def _m_k_huge(s, rng):
    _m_k(s, rng, 1e12)


def _m_info_size(s, rng):
    if rng.random() < 0.5:
        s.info.width = int(rng.choice([0, int(s.info.width) + 1, int(s.info.width) * 2]))
    else:
        s.info.height = int(rng.choice([0, int(s.info.height) - 1, 7]))


def _m_distortion(s, rng):
    """A distortion model the node does not know (it uses K of the image as published): ignorable."""
    s.info.distortion_model = str(rng.choice(["fisheye_x", "", "kannala_brandt"]))
    s.info.d = [float(x) for x in rng.normal(0, 0.1, int(rng.integers(0, 9)))]


def _m_distortion_size(s, rng):
    """A known model with a coefficient count it does not have."""
    s.info.distortion_model = str(rng.choice(["plumb_bob", "rational_polynomial", "equidistant"]))
    s.info.d = [0.01] * int(rng.choice([1, 2, 3, 6, 7, 9, 14]))


def _m_stamp(s, rng):
    """A stamp years away on the colour or the depth image, or on all three messages alike (the CameraInfo's
    alone would be no fault: it is not synchronised)."""
    off = int(rng.integers(1, 30)) * _YEAR_NS * (1 if rng.random() < 0.5 else -1)
    which = int(rng.integers(0, 3))
    s.stamp_offsets_ns = (off, off, off) if which == 2 else tuple(off if i == which else 0 for i in range(3))


def _m_depth_stamp(s, rng):
    off = int(rng.integers(1, 30)) * _YEAR_NS * (1 if rng.random() < 0.5 else -1)
    s.stamp_offsets_ns = (0, off, 0)


def _m_frame_id(s, rng):
    fid = "f" * int(rng.integers(1, 301))
    for m in (s.rgb, s.depth, s.info):
        m.header.frame_id = fid


#: name -> mutation (in place on a BadSet of copied messages)
MUTATIONS: dict[str, Callable] = {
    "rgb_encoding": _m_rgb_encoding,
    "rgb_encoding_valid": _m_rgb_encoding_valid,
    "depth_encoding": _m_depth_encoding,
    "depth_as_16UC1": _m_depth_as_16uc1,
    "step": _m_step,
    "size": _m_size,
    "truncated": _m_truncated,
    "empty": _m_empty,
    "random_bytes": _m_random_bytes,
    "random_rgb": _m_random_rgb,
    "bigendian": _m_bigendian,
    "rgb_bigendian": _m_rgb_bigendian,
    "depth_nan": _m_depth_nan,
    "depth_inf": _m_depth_inf,
    "depth_zero": _m_depth_zero,
    "depth_negative": _m_depth_negative,
    "depth_1e9": _m_depth_huge,
    "k_zero": _m_k_zero,
    "k_nan": _m_k_nan,
    "k_inf": _m_k_inf,
    "k_1e12": _m_k_huge,
    "info_size": _m_info_size,
    "distortion_model": _m_distortion,
    "distortion_size": _m_distortion_size,
    "stamp": _m_stamp,
    "depth_stamp": _m_depth_stamp,
    "frame_id": _m_frame_id,
}


_NEW_DEPTH = ("depth_nan", "depth_inf", "depth_zero", "depth_negative", "depth_1e9")
#: the mutations that leave a set the node can use (a valid encoding of the same bytes, a meaningless but
#: well-formed colour image, an ignorable distortion model, a long frame_id): it must answer them too
VALID_VARIANTS = ("rgb_encoding_valid", "random_rgb", "rgb_bigendian", "distortion_model", "frame_id")
#: a bad CameraInfo: refused as it arrives, so its set's images go with the last good CameraInfo of their size
INFO_FAULTS = ("k_zero", "k_nan", "k_inf", "k_1e12", "info_size", "distortion_size")
#: a well-formed layout of meaningless values: no check of the layout can tell it from a scene; refused when too few
#: of its pixels are valid depth (min_valid_depth_fraction), else processed like any frame (and its poses gated by
#: min_confidence like any other). Neither refusing nor answering it is a fault.
CONTENT_FAULTS = ("depth_as_16UC1",)
#: the mutations that make a set's images malformed (or its stamps): the set is refused, with its cause, before it
#: can replace anything, and never answered
MALFORMED = tuple(k for k in MUTATIONS if k not in VALID_VARIANTS + INFO_FAULTS + CONTENT_FAULTS)


def mutated(rgb, depth, info, rng: np.random.Generator, kinds: list[str] | None = None) -> BadSet:
    """A copy of the set with one or two mutations drawn from ``kinds`` (default: MALFORMED)."""
    names = list(kinds or MALFORMED)
    s = BadSet(_image_copy(rgb), _image_copy(depth), copy.deepcopy(info))
    chosen = rng.choice(names, size=min(len(names), int(rng.integers(1, 3))), replace=False)
    # a new depth image last: a byte swap or another encoding of the one it replaces would be lost with it
    chosen = sorted(chosen, key=lambda n: n in _NEW_DEPTH)
    for name in chosen:
        MUTATIONS[str(name)](s, rng)
    s.mutations = tuple(str(n) for n in chosen)
    return s


def stream_messages(frames: int = 1, objects: tuple[int, int] = (5, 5), seed: int = 717):
    """(rgb8, 32FC1, CameraInfo) of one synthetic frame of the demo objects (generated once, then cached)."""
    from std_msgs.msg import Header

    from model.offline.bop import BopDataset
    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    from .resources import cache_dir
    from .stream import FRAME_ID, make_stream_data

    data = make_stream_data(cache_dir() / "bad_input_stream", frames, objects, seed, distractors=(0, 1))
    ds = BopDataset(data, "train")
    f = ds.frame(*ds.frames()[0])
    h = Header(frame_id=FRAME_ID)
    return (
        numpy_to_image(f.rgb, "rgb8", h),
        numpy_to_image(np.asarray(f.depth_m, np.float32), "32FC1", h),
        intrinsics_to_camera_info(f.K, f.rgb.shape[1], f.rgb.shape[0], h),
    )


@dataclass
class Phase:
    """``sets`` sets at the stream rate, the first ``bad_of[0]`` of every ``bad_of[1]`` mutated."""

    name: str
    sets: int
    bad_of: tuple[int, int] = (0, 1)  # (malformed, out of): 1 of 2 = every other, 39 of 40
    kinds: list[str] | None = None  # mutations to draw from (None: MALFORMED)

    def is_bad(self, k: int) -> bool:
        bad, period = self.bad_of
        return k % period < bad


@dataclass
class PhaseResult:
    good_sent: int = 0
    good_answered: int = 0
    bad_sent: int = 0
    bad_answered: int = 0  # mutated sets answered: valid variants, a bad CameraInfo (the last good one applies)
    refused_answered: int = 0  # malformed sets answered (their images or stamps bad): must stay 0
    mutations: dict[str, int] = field(default_factory=dict)
    refused_answered_by: list[tuple[str, ...]] = field(default_factory=list)  # those sets' mutations

    @property
    def fraction(self) -> float:
        return self.good_answered / self.good_sent if self.good_sent else float("nan")

    def as_dict(self) -> dict:
        return {
            "good_sent": self.good_sent,
            "good_answered": self.good_answered,
            "good_answered_fraction": self.fraction,
            "bad_sent": self.bad_sent,
            "bad_answered": self.bad_answered,
            "malformed_answered": self.refused_answered,
            "malformed_answered_mutations": [list(m) for m in self.refused_answered_by],
        }


@dataclass
class BadInputRun:
    phases: dict[str, PhaseResult]
    log: str
    rss_mb: list[float]  # the node process's RSS, sampled through the run
    counters: dict[str, float]  # the node status' values at the end

    @property
    def tracebacks(self) -> int:
        return self.log.count("Traceback")

    @property
    def numpy_warnings(self) -> int:
        return len(_NUMPY_WARNING.findall(self.log))


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


_MAX_STAMP_NS = (2**31 - 1) * 1_000_000_000  # builtin_interfaces/Time.sec is an int32


def _publish(pubs, s: BadSet, stamp: int) -> None:
    """CameraInfo, rgb, depth of ``s`` stamped ``stamp`` (plus its offsets), in a camera driver's order."""
    for msg, off in zip((s.rgb, s.depth, s.info), s.stamp_offsets_ns, strict=True):
        ns = min(max(0, stamp + off), _MAX_STAMP_NS)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    pubs[2].publish(s.info)
    pubs[0].publish(s.rgb)
    pubs[1].publish(s.depth)


def run_bad_input(
    phases: list[Phase],
    rate_hz: float = 20.0,
    params: dict | None = None,
    seed: int = 0,
    warmup_s: float = 3.0,
    settle_s: float = 1.5,
    pool: int = 96,
) -> BadInputRun:
    """Start a pose_node process (defaults, ``params`` over them) and play ``phases`` one after the other at
    ``rate_hz``, after at least ``warmup_s`` of good sets and until three were answered (the first detection). A
    set is answered when a
    ``~/detections`` message with its stamp arrives; the good sets' answers are counted per phase."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from vision_msgs.msg import Detection3DArray

    from pose_node.params import default_topics

    from .stream import NodeProcess, wait_matched

    rng = np.random.default_rng(seed)
    rgb, depth, info = stream_messages()
    pools: dict[str, list[BadSet]] = {}
    for ph in phases:  # built before the stream: publishing must keep the rate
        key = ",".join(ph.kinds or [])
        if key not in pools and any(ph.is_bad(k) for k in range(ph.bad_of[1])):
            pools[key] = [mutated(rgb, depth, info, rng, ph.kinds) for _ in range(pool)]
    good = BadSet(rgb, depth, info)
    proc = NodeProcess({"diagnostics_period": 0.5, **(params or {})}, client_name="rgbd_pose_bad_input")
    node = proc.node
    answered: set[int] = set()
    diags: list = []
    lock = threading.Lock()

    def on_detections(msg):
        with lock:
            answered.add(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    node.create_subscription(Detection3DArray, "/pose_node/detections", on_detections, 100)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.append(m), 50)
    topics = default_topics()
    q = qos_profile_sensor_data
    pubs = (
        node.create_publisher(Image, topics["rgb"], q),
        node.create_publisher(Image, topics["depth"], q),
        node.create_publisher(CameraInfo, topics["camera_info"], q),
    )
    rss: list[float] = []
    sent: list[tuple[str, int, BadSet]] = []  # (phase, stamp of the set, set)
    try:
        deadline = time.monotonic() + 120
        while not diags:
            if not proc.alive() or time.monotonic() > deadline:
                raise RuntimeError("pose_node did not start:\n" + proc.log())
            time.sleep(0.1)
        if not wait_matched(pubs, 60, proc.alive):
            raise RuntimeError("pose_node did not subscribe:\n" + proc.log())
        period = 1.0 / rate_hz
        # warm-up: good sets until the node answers them (the first detection, then tracks), at least warmup_s
        t_end, t_next = time.monotonic() + warmup_s, time.monotonic()
        warm_deadline = time.monotonic() + 120
        while time.monotonic() < t_end or len(answered) < 3:
            if time.monotonic() > warm_deadline or not proc.alive():
                raise RuntimeError(f"pose_node answered {len(answered)} warm-up frames:\n" + proc.log())
            _publish(pubs, good, time.time_ns())
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        plan = []
        for ph in phases:
            bad_pool = pools.get(",".join(ph.kinds or []), [])
            for k in range(ph.sets):
                plan.append((ph.name, bad_pool[int(rng.integers(len(bad_pool)))] if ph.is_bad(k) else good))
        t_next = time.monotonic()
        for k, (name, s) in enumerate(plan):
            stamp = time.time_ns()
            _publish(pubs, s, stamp)
            sent.append((name, stamp, s))
            if k % 10 == 0:
                r = _rss_mb(proc.proc.pid)
                if r is not None:
                    rss.append(r)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(settle_s)  # the last frames are still in the node
        r = _rss_mb(proc.proc.pid)
        if r is not None:
            rss.append(r)
    finally:
        proc.close()
    results = {ph.name: PhaseResult() for ph in phases}
    with lock:
        got = set(answered)
    for name, stamp, s in sent:
        r = results.get(name)
        if r is None:
            continue
        hit = stamp in got and s.stamp_offsets_ns[0] == 0
        if s.good:
            r.good_sent += 1
            r.good_answered += hit
        else:
            r.bad_sent += 1
            r.bad_answered += hit
            r.refused_answered += hit and s.malformed
            if hit and s.malformed:
                r.refused_answered_by.append(s.mutations)
            for m in s.mutations:
                r.mutations[m] = r.mutations.get(m, 0) + 1
    counters = {}
    for arr in reversed(diags):
        node_st = [st for st in arr.status if st.name.endswith(": node")]
        if node_st:
            for kv in node_st[0].values:
                try:
                    counters[kv.key] = float(kv.value)
                except ValueError:
                    pass
            break
    return BadInputRun(results, proc.log(), rss, counters)


def standard_phases(control: int, every_other: int, one_in_40: int, blocks: int = 1, variants: int = 0) -> list[Phase]:
    """Control and fuzzed phases, control and every-other alternated in ``blocks`` rounds (load that drifts over
    the run hits both): every set valid; every other set malformed; then 39 of 40 malformed; then ``variants``
    sets with every other CameraInfo bad (INFO_FAULTS), as many with every other set a valid variant
    (VALID_VARIANTS), and as many with every other set's depth meaningless (CONTENT_FAULTS). Each number is a
    count of sets."""
    out = []
    for b in range(blocks):
        out += [
            Phase(f"control#{b}", control // blocks),
            Phase(f"every_other#{b}", every_other // blocks, (1, 2)),
        ]
    if one_in_40:
        out.append(Phase("39_of_40#0", one_in_40, (39, 40)))
    if variants:
        out.append(Phase("camera_info#0", variants, (1, 2), list(INFO_FAULTS)))
        out.append(Phase("valid_variants#0", variants, (1, 2), list(VALID_VARIANTS)))
        out.append(Phase("meaningless_depth#0", variants, (1, 2), list(CONTENT_FAULTS)))
    return out


def merged(run: BadInputRun) -> dict[str, PhaseResult]:
    """The phases of ``run`` with their blocks ("control#0", "control#1") added up."""
    out: dict[str, PhaseResult] = {}
    for name, r in run.phases.items():
        m = out.setdefault(name.split("#")[0], PhaseResult())
        m.good_sent += r.good_sent
        m.good_answered += r.good_answered
        m.bad_sent += r.bad_sent
        m.bad_answered += r.bad_answered
        m.refused_answered += r.refused_answered
        m.refused_answered_by += r.refused_answered_by
        for k, v in r.mutations.items():
            m.mutations[k] = m.mutations.get(k, 0) + v
    return out


def bench_bad_input(repeats: int = 200) -> dict[str, dict]:
    """Good frames answered by a pose_node process (defaults, mode track) on a 20 Hz stream: all sets valid
    (control) against every other set malformed and 39 of 40 malformed (MALFORMED), in one run, control and
    every-other alternated in two blocks; then every other CameraInfo bad, every other set a valid variant, and
    every other depth meaningless (standard_phases). ``repeats`` <= 50 (``--quick``): 40 + 80 + 160 + 3 x 40 sets,
    else 200 + 400 + 2000 (50 good ones among them) + 3 x 200. Also the node log's tracebacks and numpy warnings
    and its RSS."""
    if repeats <= 50:
        phases = standard_phases(40, 80, 160, blocks=2, variants=40)
    else:
        phases = standard_phases(200, 400, 2000, blocks=2, variants=200)
    run = run_bad_input(phases)
    out: dict[str, dict] = {name: r.as_dict() for name, r in merged(run).items()}
    control = out["control"]["good_answered_fraction"]
    for name in ("every_other", "39_of_40", "camera_info", "valid_variants", "meaningless_depth"):
        if name in out and control:
            out[name]["relative_to_control"] = out[name]["good_answered_fraction"] / control
    out["node"] = {
        "tracebacks": run.tracebacks,
        "numpy_warnings": run.numpy_warnings,
        "rss_start_mb": run.rss_mb[0] if run.rss_mb else float("nan"),
        "rss_end_mb": run.rss_mb[-1] if run.rss_mb else float("nan"),
        "rss_peak_mb": max(run.rss_mb) if run.rss_mb else float("nan"),
        **{k: v for k, v in run.counters.items() if k.startswith(("frames_", "sync_", "stamp_", "depth_"))},
    }
    return out


def main(argv=None) -> int:
    import argparse
    import json

    from .resources import apply_loopback_dds

    ap = argparse.ArgumentParser(prog="python -m rgbd_pose.bad_input")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    apply_loopback_dds()
    print(json.dumps(bench_bad_input(50 if args.quick else 200), indent=2))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
