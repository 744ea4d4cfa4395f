"""pose_node end to end over loopback DDS: in-process and as a separate process.

Checked: poses on /pose_node/<object>/pose(s) with the input's stamp and frame,
equal to the offline pipeline's and scoring the offline evaluation's ADD(-S);
every bad input reported on /diagnostics by cause while the next good frame
still comes out; sync with skewed stamps; SetParameters from another node;
external masks; lifecycle transitions; a node process stopped by SIGTERM or
SIGINT with a frame in the pipeline. The reliability faults are in
test_node_faults.py.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import DDS_ENV
from node_harness import (
    Spinner,
    demo_checkpoint,
    frame_messages,
    synthetic_scenes,
    wait_for,
)

rclpy = pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from tf2_msgs.msg import TFMessage  # noqa: E402
from vision_msgs.msg import Detection3DArray, VisionInfo  # noqa: E402

from model.inference.results import most_confident_first  # noqa: E402
from msg_adapters import numpy_to_image, pose_to_matrix  # noqa: E402
from pose_node.node import PoseNode  # noqa: E402
from rgbd_pose.bench import noisy_frame  # noqa: E402

OPEN_THRESHOLDS = [  # publish everything the pipeline computed: the tests compare against it
    Parameter("max_sigma", value=1.0),
    Parameter("min_inlier_ratio", value=0.0),
    Parameter("min_seg_score", value=0.0),
    Parameter("min_confidence", value=0.0),
    Parameter("max_instances", value=1000),
    Parameter("diagnostics_period", value=0.2),
    Parameter("mode", value="detect"),  # every frame detected, as the offline pipeline does (test_node_track.py tracks)
]


def stamp_of(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def ns_of(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def camera_topics(prefix: str = "") -> dict[str, str]:
    """The node's default input topics (relative: they resolve in its namespace, here the root), under ``prefix``."""
    from pose_node.params import default_topics

    return {k: f"{prefix}/{v.lstrip('/')}" for k, v in default_topics().items() if k != "mask"}


class Client:
    """The test's side: publishers of camera topics, recorders of everything the nodes publish."""

    def __init__(self, context, names, prefix="", node_name="pose_node", tag="client"):
        self.node = rclpy.create_node(f"test_{tag}", context=context)
        self.node_name = node_name  # statuses are this node's only: other nodes in the test share /diagnostics
        self.lock = threading.Lock()
        self.arrays, self.poses, self.covs, self.diags = {}, {}, {}, []
        self.detections, self.tf = {}, {}  # stamp -> Detection3DArray / the TFMessages' transforms
        self.sent = 0  # len(self.diags) when the last send() began
        for name in names:
            self.node.create_subscription(
                PoseArray, f"/{node_name}/{name}/poses", lambda m, n=name: self._add(self.arrays, n, m), 10
            )
            self.node.create_subscription(
                PoseStamped, f"/{node_name}/{name}/pose", lambda m, n=name: self._add(self.poses, n, m), 10
            )
            self.node.create_subscription(
                PoseWithCovarianceStamped,
                f"/{node_name}/{name}/pose_with_covariance",
                lambda m, n=name: self._add(self.covs, n, m),
                10,
            )
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 50)
        self.node.create_subscription(Detection3DArray, f"/{node_name}/detections", self._detections, 10)
        self.node.create_subscription(TFMessage, "/tf", self._tf, 100)
        q = qos_profile_sensor_data
        self.topics = camera_topics(prefix)  # where the node under test listens (its defaults, under prefix)
        self.rgb = self.node.create_publisher(Image, self.topics["rgb"], q)
        self.depth = self.node.create_publisher(Image, self.topics["depth"], q)
        self.info = self.node.create_publisher(CameraInfo, self.topics["camera_info"], q)
        self.mask = self.node.create_publisher(Image, f"{prefix}/labels", q)
        self.names = list(names)

    def _add(self, store, name, msg):
        with self.lock:
            store.setdefault(ns_of(msg.header.stamp), {})[name] = msg

    def _detections(self, msg):
        with self.lock:
            self.detections[ns_of(msg.header.stamp)] = msg

    def _tf(self, msg):
        with self.lock:
            for tr in msg.transforms:
                self.tf.setdefault(ns_of(tr.header.stamp), []).append(tr)

    def _diag(self, msg):
        with self.lock:
            self.diags.append(msg)

    def send(self, rgb, depth, info, mask=None, node=None):
        with self.lock:
            self.sent = len(self.diags)  # status(since=sent): a one-period status may come before send returns
        self.info.publish(info)
        if node is not None:  # camera_info is taken as the latest one: let it land first
            wait_for(
                lambda: (
                    node._infos.latest() is not None
                    and ns_of(node._infos.latest().header.stamp) == ns_of(info.header.stamp)
                ),
                5,
            )
        if mask is not None:
            self.mask.publish(mask)
        self.rgb.publish(rgb)
        self.depth.publish(depth)

    def arrays_at(self, stamp_ns, timeout=30.0):
        ok = wait_for(lambda: len(self.arrays.get(stamp_ns, {})) == len(self.names), timeout)
        assert ok, f"no PoseArray for every object at stamp {stamp_ns}: got {sorted(self.arrays.get(stamp_ns, {}))}"
        return self.arrays[stamp_ns]

    def status(self, suffix, predicate, timeout=15.0, since=None):
        """The first status of this client's node named '<node>: <suffix>' (any name: None) satisfying
        ``predicate``, arriving from now."""
        start = len(self.diags) if since is None else since  # since: an earlier len(self.diags)
        found = []

        def look():
            with self.lock:
                for arr in self.diags[start:]:
                    for s in arr.status:
                        mine = (
                            s.name == f"{self.node_name}: {suffix}"
                            if suffix is not None
                            else s.name.startswith(f"{self.node_name}: ")
                        )
                        if mine and predicate(s):
                            found.append(s)
                            return True
            return False

        if not wait_for(look, timeout):
            with self.lock:
                seen = [(s.name, s.message) for a in self.diags[start:] for s in a.status if s.name.endswith(": node")]
            raise AssertionError(f"no '{suffix}' diagnostic status matching in {timeout} s; node statuses: {seen[-3:]}")
        return found[0]


def values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    root = tmp_path_factory.mktemp("node")
    ckpt = demo_checkpoint()
    ds = synthetic_scenes(root / "data", scenes=1, images=3)
    from model.inference.pipeline import PosePipeline

    pipe = PosePipeline.from_checkpoint(ckpt, node_pipeline_config())  # what a node with default parameters runs
    names = [o.name for o in pipe.objects]
    return SimpleNamespace(root=root, ckpt=ckpt, ds=ds, objects=pipe.objects, names=names, pipe=pipe)


@pytest.fixture(scope="module")
def rig(assets):
    ctx = Context()
    rclpy.init(context=ctx)
    node = PoseNode(
        context=ctx,
        parameter_overrides=[
            Parameter("checkpoint", value=str(assets.ckpt)),
            Parameter("publish_tf", value=True),
            *OPEN_THRESHOLDS,
        ],
    )
    assert node.trigger_configure().name == "SUCCESS"
    assert node.trigger_activate().name == "SUCCESS"
    client = Client(ctx, assets.names)
    spinner = Spinner(ctx, node, client.node)
    assert wait_for(lambda: client.rgb.get_subscription_count() and client.depth.get_subscription_count(), 10)
    time.sleep(0.5)
    yield SimpleNamespace(ctx=ctx, node=node, client=client, spinner=spinner, **vars(assets))
    spinner.stop()
    node.destroy_node()
    client.node.destroy_node()
    rclpy.shutdown(context=ctx)


def node_pipeline_config():
    """The pipeline settings of a node with default parameters (verification + ICP on)."""
    from pose_node.params import default_params, pipeline_config

    return pipeline_config(default_params())


def offline(assets, frame, instances=None):
    dets, _ = assets.pipe.estimate(frame.rgb, frame.depth_m, frame.K, instances)
    return [d for d in dets if not d.degenerate]


def assert_same_poses(arrays, dets, objects):
    for o in objects:
        mine = most_confident_first([d for d in dets if d.obj_id == o.obj_id])  # the node's order
        got = arrays[o.name].poses
        assert len(got) == len(mine), o.name
        for pose, d in zip(got, mine, strict=True):
            R, t = pose_to_matrix(pose)
            np.testing.assert_allclose(t, d.t_m2c, atol=1e-6)
            np.testing.assert_allclose(R, d.R_m2c, atol=1e-6)


_stamp = [0]


def next_stamp() -> int:
    """A fresh stamp by the wall clock (the node drops frames older than max_age_ms), after the last one."""
    _stamp[0] = max(_stamp[0] + 1_000_000, time.time_ns())
    return _stamp[0]


def test_poses_carry_the_input_header_and_equal_the_offline_pipeline(rig):
    from model.offline.evaluate import evaluate
    from model.offline.scoring import score_frame, visib_fractions

    objects = {o.obj_id: o for o in rig.objects}
    records, compared = [], 0
    for scene_id, im_id in rig.ds.frames():
        frame = rig.ds.frame(scene_id, im_id)
        stamp = next_stamp()
        rgb, depth, info = frame_messages(frame, stamp, frame_id="cam_optical")
        rig.client.send(rgb, depth, info, node=rig.node)
        arrays = rig.client.arrays_at(stamp)
        for name, msg in arrays.items():
            assert ns_of(msg.header.stamp) == stamp and msg.header.frame_id == "cam_optical", name
        dets = offline(rig, frame)
        assert_same_poses(arrays, dets, rig.objects)
        compared += len(dets)
        n_classes = len({d.obj_id for d in dets})
        wait_for(lambda s=stamp, n=n_classes: len(rig.client.poses.get(s, {})) == n, 5)
        for name, msg in rig.client.poses.get(stamp, {}).items():  # PoseStamped = the most confident instance
            assert msg.header.frame_id == "cam_optical"
            np.testing.assert_allclose(pose_to_matrix(msg.pose)[1], pose_to_matrix(arrays[name].poses[0])[1])
        assert set(rig.client.poses.get(stamp, {})) == {objects[d.obj_id].name for d in dets}
        # with each PoseStamped, the same pose with the offline pipeline's calibrated covariance
        wait_for(lambda s=stamp, n=n_classes: len(rig.client.covs.get(s, {})) == n, 5)
        assert set(rig.client.covs.get(stamp, {})) == set(rig.client.poses[stamp])
        for name, msg in rig.client.covs[stamp].items():
            assert msg.header.frame_id == "cam_optical" and ns_of(msg.header.stamp) == stamp
            R, t = pose_to_matrix(msg.pose.pose)
            R0, t0 = pose_to_matrix(rig.client.poses[stamp][name].pose)
            np.testing.assert_allclose(t, t0)
            np.testing.assert_allclose(R, R0, atol=1e-9)
            d = min((d for d in dets if objects[d.obj_id].name == name), key=lambda d: np.linalg.norm(d.t_m2c - t))
            assert d.covariance is not None, "the shipped checkpoint carries covariance.json"
            np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), d.covariance, rtol=1e-6)
        assert_detections_match(rig, stamp, arrays, dets, "cam_optical")
        published = [
            SimpleNamespace(obj_id=objects_id, R_m2c=R, t_m2c=t, sigma=None, degenerate=False)
            for objects_id, o in objects.items()
            for R, t in map(pose_to_matrix, arrays[o.name].poses)
        ]
        records += score_frame(
            published,
            rig.ds.gt(scene_id, im_id),
            objects,
            scene_id,
            im_id,
            visib_fractions(rig.ds, scene_id, im_id),
            0.1,
        )  # evaluate's default
    metrics = evaluate(rig.ckpt, rig.ds.root, "train", rig.root / "eval", progress=False, config=node_pipeline_config())
    from model.offline.scoring import summarise

    assert compared > 0, "the frames gave detections to compare"
    mine = summarise(records, objects, False, len(rig.ds.frames()), 0.0)
    assert metrics["per_object"] and set(metrics["per_object"]) == set(mine["per_object"])
    for obj_id, v in metrics["per_object"].items():
        assert mine["per_object"][obj_id]["add_s_accuracy_0.1d"] == pytest.approx(v["add_s_accuracy_0.1d"])
        assert mine["per_object"][obj_id]["add_s_auc"] == pytest.approx(v["add_s_auc"], abs=1e-6)  # via quaternions
    assert mine["mean"]["add_s_accuracy_0.1d"] == pytest.approx(metrics["mean"]["add_s_accuracy_0.1d"])
    node_status = rig.client.status("node", lambda s: int(values(s)["frames_processed"]) >= 3)
    v = values(node_status)
    assert float(v["latency_p50_ms"]) > 0 and v["device"] == "cpu" and str(rig.ckpt) in v["model"]


def assert_detections_match(rig, stamp, arrays, dets, frame_id, tf_prefix="rgbd_pose/"):
    """~/detections holds every published instance (the PoseArrays' poses), with its object's name, its
    confidence, the offline covariance, the model's box and an id; /tf has one frame per instance at its pose."""
    from pose_node.outputs import extents

    assert wait_for(lambda: stamp in rig.client.detections, 10), "no ~/detections for the frame"
    msg = rig.client.detections[stamp]
    assert msg.header.frame_id == frame_id and ns_of(msg.header.stamp) == stamp
    by_name = {}
    for det in msg.detections:
        assert det.header.frame_id == frame_id and ns_of(det.header.stamp) == stamp
        by_name.setdefault(det.results[0].hypothesis.class_id, []).append(det)
    objects = {o.name: o for o in rig.objects}
    assert {n: len(v) for n, v in by_name.items()} == {n: len(a.poses) for n, a in arrays.items() if a.poses}
    for name, got in by_name.items():
        for det, pose in zip(got, arrays[name].poses, strict=True):  # the same order: most confident first
            R, t = pose_to_matrix(det.results[0].pose.pose)
            R0, t0 = pose_to_matrix(pose)
            np.testing.assert_allclose(t, t0)
            np.testing.assert_allclose(R, R0, atol=1e-9)
            d = min((d for d in dets if objects[name].obj_id == d.obj_id), key=lambda d: np.linalg.norm(d.t_m2c - t))
            assert det.results[0].hypothesis.score == pytest.approx(d.confidence)
            np.testing.assert_allclose(np.asarray(det.results[0].pose.covariance).reshape(6, 6), d.covariance)
            size = det.bbox.size
            np.testing.assert_allclose([size.x, size.y, size.z], extents(objects[name]))
            np.testing.assert_allclose(pose_to_matrix(det.bbox.center)[1], t)
            assert det.id.startswith(f"{name}_") and det.id[len(name) + 1 :].isdigit()
    ids = [det.id for det in msg.detections]
    assert len(set(ids)) == len(ids)
    assert wait_for(lambda: len(rig.client.tf.get(stamp, [])) == len(ids), 10), "no /tf frame per instance"
    tfs = {tr.child_frame_id: tr for tr in rig.client.tf[stamp]}
    assert set(tfs) == {f"{tf_prefix}{i}" for i in ids}
    for det in msg.detections:
        tr = tfs[f"{tf_prefix}{det.id}"]
        assert tr.header.frame_id == frame_id
        p = det.results[0].pose.pose
        got = [tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z]
        np.testing.assert_allclose(got, [p.position.x, p.position.y, p.position.z])
        q = tr.transform.rotation
        np.testing.assert_allclose(
            [q.x, q.y, q.z, q.w], [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
        )
    return msg


def test_ids_stay_put_on_a_static_scene_with_fresh_noise_over_detections_and_tf(rig):
    """With the node's own publish thresholds (what a user gets): the same ids frame after frame."""
    from pose_node.params import BY_NAME

    thresholds = ("max_sigma", "min_inlier_ratio", "min_seg_score", "min_confidence")
    assert all(
        r.successful for r in _set(rig.client.node, rig.node.get_name(), {n: BY_NAME[n].default for n in thresholds})
    )
    frame = good_frame(rig)
    rng = np.random.default_rng(11)
    labels = []
    try:
        for _ in range(6):
            stamp = next_stamp()
            rig.client.send(*frame_messages(noisy_frame(frame, rng), stamp, frame_id="cam_optical"), node=rig.node)
            rig.client.arrays_at(stamp)
            assert wait_for(lambda s=stamp: s in rig.client.detections, 10)
            labels.append(sorted(d.id for d in rig.client.detections[stamp].detections))
            assert len(labels[-1]) >= 2, f"the scene's instances are published in every frame: {labels}"
            assert wait_for(lambda s=stamp: s in rig.client.tf, 10)
            frames = sorted(t.child_frame_id for t in rig.client.tf[stamp])
            assert frames == sorted(f"rgbd_pose/{i}" for i in labels[-1])
    finally:
        _set(rig.client.node, rig.node.get_name(), {p.name: p.value for p in OPEN_THRESHOLDS if p.name in thresholds})
    seen = set().union(*map(set, labels))
    # zero id changes: no instance got a second id (an instance that drops out and back keeps its id)
    assert len(seen) == max(map(len, labels)), labels


def test_object_info_is_latched_and_points_to_the_object_set(rig):
    import yaml
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    got = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    # joins late; left in place (destroying it under the spinning executor races the executor)
    rig.client.node.create_subscription(VisionInfo, "/pose_node/object_info", got.append, qos)
    assert wait_for(lambda: got, 10), "a late subscriber gets the latched VisionInfo"
    info = got[0]
    assert info.method.startswith("rgbd_pose ") and "Tian et al." in info.method and str(rig.ckpt) in info.method
    assert os.path.isfile(info.database_location)
    doc = yaml.safe_load(open(info.database_location).read())
    assert [o["class_id"] for o in doc["objects"]] == [o.name for o in rig.objects]
    for entry, o in zip(doc["objects"], rig.objects, strict=True):
        assert entry["obj_id"] == o.obj_id and entry["diameter_m"] == pytest.approx(o.diameter, abs=1e-6)
        assert (entry["continuous_axis"] is None) == (o.continuous_axis is None)
        assert len(entry["symmetries_discrete"]) == len(o.symmetries_discrete)
    assert "optical frame" in doc["model_frame"]
    import zlib

    assert info.database_version == zlib.crc32(open(info.database_location, "rb").read()) & 0x7FFFFFFF


def test_next_best_hypotheses_reach_detections_when_asked_for_at_run_time(rig):
    frame = good_frame(rig)
    assert _set(rig.client.node, rig.node.get_name(), {"hypotheses_per_detection": 3})[0].successful
    try:
        stamp = next_stamp()
        rig.client.send(*frame_messages(frame, stamp, frame_id="cam_optical"), node=rig.node)
        rig.client.arrays_at(stamp)
        assert wait_for(lambda: stamp in rig.client.detections, 10)
        dets = rig.client.detections[stamp].detections
        assert dets and all(1 <= len(d.results) <= 3 for d in dets)
        assert any(len(d.results) > 1 for d in dets), "some instance has a distinct next-best pose"
        for d in dets:
            assert len({r.hypothesis.class_id for r in d.results}) == 1
            assert all(0.0 <= r.hypothesis.score <= 1.0 for r in d.results)
            assert all(r.pose.covariance[0] == -1.0 for r in d.results[1:])  # unknown for the next-best
            assert d.results[0].pose.covariance[0] > 0
    finally:
        assert _set(rig.client.node, rig.node.get_name(), {"hypotheses_per_detection": 1})[0].successful


def good_frame(rig, k=0):
    s, i = rig.ds.frames()[k]
    return rig.ds.frame(s, i)


def _bad_rgb_encoding(rgb, depth, info):
    rgb.encoding = "yuv422"
    return rgb, depth, info


def _bad_depth_encoding(rgb, depth, info):
    depth.encoding = "mono8"
    return rgb, depth, info


def _bad_step(rgb, depth, info):
    rgb.step = rgb.width * 3 - 1
    return rgb, depth, info


def _bad_length(rgb, depth, info):
    depth.data = depth.data[: len(depth.data) // 2]
    return rgb, depth, info


def _size_mismatch(rgb, depth, info):
    half = np.zeros((depth.height // 2, depth.width // 2), np.uint16) + 700
    return rgb, numpy_to_image(half, "16UC1", depth.header), info


def _bad_camera_info(rgb, depth, info):
    info.k = [0.0] * 9
    return rgb, depth, info


def _no_valid_depth(rgb, depth, info):
    zero = np.zeros((depth.height, depth.width), np.uint16)
    return rgb, numpy_to_image(zero, "16UC1", depth.header), info


def _huge(rgb, depth, info):
    rgb.width, rgb.height, rgb.step, rgb.data = 40000, 40000, 120000, b""
    return rgb, depth, info


BAD = {
    "unsupported rgb encoding": (_bad_rgb_encoding, "UnsupportedEncodingError", "yuv422"),
    "unsupported depth encoding": (_bad_depth_encoding, "UnsupportedEncodingError", "mono8"),
    "wrong step": (_bad_step, "StepError", "step"),
    "wrong data length": (_bad_length, "DataLengthError", "data"),
    "rgb/depth sizes differ": (_size_mismatch, "ImageSizeMismatchError", "320"),
    "invalid camera info": (_bad_camera_info, "InvalidCameraInfoError", "uncalibrated"),
    "no valid depth": (_no_valid_depth, "no_valid_depth", "0 pixels of valid depth"),
    "huge image": (_huge, "image_too_large", "40000x40000"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_named_on_diagnostics_and_the_next_good_frame_is_processed(rig, case):
    spoil, cause, detail = BAD[case]
    frame = good_frame(rig)
    bad_stamp = next_stamp()
    rig.client.send(*spoil(*frame_messages(frame, bad_stamp)), node=rig.node)
    st = rig.client.status("input", lambda s: cause in s.message, since=rig.client.sent)
    assert st.level in (b"\x01", b"\x02") and detail in st.message, st.message
    assert values(st)[f"rejected_{cause}"] == "1"
    good_stamp = next_stamp()
    rig.client.send(*frame_messages(frame, good_stamp), node=rig.node)
    rig.client.arrays_at(good_stamp)
    assert bad_stamp not in rig.client.arrays and bad_stamp not in rig.client.poses  # nothing uncomputed


def test_stamps_that_never_sync_are_reported(rig):
    frame = good_frame(rig)
    stamp = next_stamp()
    rgb, depth, info = frame_messages(frame, stamp)
    depth.header.stamp = stamp_of(stamp + 500_000_000)  # half a second apart, slop 20 ms
    rig.client.send(rgb, depth, info, node=rig.node)
    st = rig.client.status("node", lambda s: "do not synchronise" in s.message, since=rig.client.sent)
    assert st.level == b"\x01"
    assert stamp not in rig.client.arrays
    good = next_stamp()
    rig.client.send(*frame_messages(frame, good), node=rig.node)
    rig.client.arrays_at(good)


def test_skewed_stamps_inside_slop_are_synchronised_and_keep_the_rgb_stamp(rig):
    frame = good_frame(rig, 1)
    stamp = next_stamp()
    rgb, depth, info = frame_messages(frame, stamp, depth_encoding="16UC1")  # millimetres, as from a RealSense
    depth.header.stamp = stamp_of(stamp + 12_000_000)  # 12 ms late, slop 20 ms
    rig.client.send(rgb, depth, info, node=rig.node)
    arrays = rig.client.arrays_at(stamp)
    assert all(ns_of(m.header.stamp) == stamp for m in arrays.values())


def _set(client_node, target, params, timeout=5.0):
    from rcl_interfaces.srv import SetParameters

    cli = client_node.create_client(SetParameters, f"/{target}/set_parameters")
    assert cli.wait_for_service(5.0)
    fut = cli.call_async(
        SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in params.items()])
    )
    assert wait_for(fut.done, timeout)
    client_node.destroy_client(cli)
    return fut.result().results


def test_thresholds_change_at_run_time_through_set_parameters(rig):
    node_name = rig.node.get_name()
    bad = _set(rig.client.node, node_name, {"max_sigma": 2.0})
    assert not bad[0].successful and "max_sigma" in bad[0].reason and "range" in bad[0].reason
    assert _set(rig.client.node, node_name, {"min_inlier_ratio": 0})[0].successful  # an integer for a double: 0.0
    assert rig.node.p("min_inlier_ratio") == 0.0 and isinstance(rig.node.p("min_inlier_ratio"), float)
    bad = _set(rig.client.node, node_name, {"max_sigma": "high"})
    assert not bad[0].successful and "DOUBLE" in bad[0].reason
    bad = _set(rig.client.node, node_name, {"checkpoint": "/elsewhere"})
    assert not bad[0].successful  # read-only: takes a reconfigure
    ok = _set(rig.client.node, node_name, {"max_sigma": 0.0, "warn_sigma": 0.0})
    assert all(r.successful for r in ok)
    assert rig.node.p("max_sigma") == 0.0
    try:
        frame = good_frame(rig, 2)
        stamp = next_stamp()
        rig.client.send(*frame_messages(frame, stamp), node=rig.node)
        arrays = rig.client.arrays_at(stamp)
        assert all(len(m.poses) == 0 for m in arrays.values())  # nothing passes sigma <= 0
        time.sleep(0.3)
        assert stamp not in rig.client.poses
        assert offline(rig, frame), "the frame has detections: each is refused by max_sigma 0"
        # the frame's own report: a later "no input" status repeats its message without the values
        st = rig.client.status(
            None, lambda s: s.message.startswith("not published") and "max_sigma" in s.message, since=rig.client.sent
        )
        assert st.level == b"\x01"
        v = values(st)  # the per-object values, among them whether the pose is a twin's (docs/refine.md)
        assert {"sigma", "anchor", "fit_residual_mm"} <= set(v) and v["from_twin"] in ("true", "false")
    finally:
        _set(rig.client.node, node_name, {"max_sigma": 1.0, "warn_sigma": 0.15})


def test_markers_and_debug_image_when_enabled_at_run_time(rig):
    from visualization_msgs.msg import MarkerArray

    from msg_adapters import image_to_numpy

    got = {}
    subs = [
        rig.client.node.create_subscription(MarkerArray, "/pose_node/markers", lambda m: got.setdefault("m", m), 5),
        rig.client.node.create_subscription(Image, "/pose_node/debug_image", lambda m: got.setdefault("d", m), 5),
    ]
    assert all(
        r.successful
        for r in _set(rig.client.node, rig.node.get_name(), {"publish_markers": True, "publish_debug": True})
    )
    try:
        frame = good_frame(rig)
        stamp = next_stamp()
        rig.client.send(*frame_messages(frame, stamp, frame_id="dbg_optical"), node=rig.node)
        arrays = rig.client.arrays_at(stamp)
        assert wait_for(lambda: "m" in got and "d" in got, 10)
        img = image_to_numpy(got["d"])
        assert img.shape == frame.rgb.shape and got["d"].header.frame_id == "dbg_optical"
        assert ns_of(got["d"].header.stamp) == stamp
        n_poses = sum(len(m.poses) for m in arrays.values())
        meshes = [mk for mk in got["m"].markers if mk.action == mk.ADD]
        assert len(meshes) == n_poses and all(mk.header.frame_id == "dbg_optical" for mk in meshes)
        # the overlay draws each published pose that lies in front of the camera and inside the image
        K = frame.K
        visible = [
            p
            for m in arrays.values()
            for p in m.poses
            if p.position.z > 0.05
            and 0 <= K[0, 0] * p.position.x / p.position.z + K[0, 2] < img.shape[1]
            and 0 <= K[1, 1] * p.position.y / p.position.z + K[1, 2] < img.shape[0]
        ]
        assert visible, "the shipped checkpoint published no pose inside the image for this frame"
        assert not np.array_equal(img, frame.rgb)
    finally:
        _set(rig.client.node, rig.node.get_name(), {"publish_markers": False, "publish_debug": False})
        for sub in subs:
            rig.client.node.destroy_subscription(sub)


def test_a_topic_that_no_subscription_matched_gets_no_message_built(rig, monkeypatch):
    """Outputs.publish skips a topic without a matched subscription (``heard``): the debug image, enabled, is
    not drawn while nobody listens, and is once a subscription matches."""
    import pose_node.outputs as outputs

    drawn = []
    draw = outputs.debug_image
    monkeypatch.setattr(outputs, "debug_image", lambda *a, **k: drawn.append(1) or draw(*a, **k))
    assert all(r.successful for r in _set(rig.client.node, rig.node.get_name(), {"publish_debug": True}))
    sub = None
    try:
        debug = rig.node._outputs.debug
        assert debug.get_subscription_count() == 0 and not outputs.heard(debug)
        stamp = next_stamp()
        rig.client.send(*frame_messages(good_frame(rig), stamp), node=rig.node)
        assert rig.client.arrays_at(stamp), "the frame was processed"
        assert drawn == []
        got = []
        sub = rig.client.node.create_subscription(Image, "/pose_node/debug_image", got.append, 5)
        assert wait_for(lambda: outputs.heard(debug), 10)
        stamp = next_stamp()
        rig.client.send(*frame_messages(good_frame(rig), stamp), node=rig.node)
        assert wait_for(lambda: any(ns_of(m.header.stamp) == stamp for m in got), 10)
        assert drawn == [1]
    finally:
        _set(rig.client.node, rig.node.get_name(), {"publish_debug": False})
        if sub is not None:
            rig.client.node.destroy_subscription(sub)


# ---- external masks: empty, tiny, no depth under the mask, and the real thing ----


@pytest.fixture(scope="module")
def mask_rig(rig):
    node = PoseNode(
        "pose_node_mask",
        context=rig.ctx,
        parameter_overrides=[
            Parameter("checkpoint", value=str(rig.ckpt)),
            Parameter("use_external_mask", value=True),
            *(Parameter(f"{k}_topic", value=v) for k, v in camera_topics("/m").items()),
            Parameter("mask_topic", value="/m/labels"),
            *OPEN_THRESHOLDS,
        ],
    )
    assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"
    client = Client(rig.ctx, rig.names, prefix="/m", node_name="pose_node_mask", tag="mask_client")
    rig.spinner.add(node)
    rig.spinner.add(client.node)
    assert wait_for(lambda: client.mask.get_subscription_count() > 0, 10)
    time.sleep(0.5)
    yield SimpleNamespace(node=node, client=client)
    rig.spinner.executor.remove_node(node)
    node.destroy_node()


def _labels(rig, scene_id, im_id):
    labels = np.zeros(rig.ds.frame(scene_id, im_id).depth_m.shape, np.uint16)
    for k, g in enumerate(rig.ds.gt(scene_id, im_id)):
        labels[rig.ds.mask(scene_id, im_id, k)] = g.obj_id
    return labels


def test_external_label_image_replaces_the_segmentation(rig, mask_rig):
    from model.inference.segnet import instances_from_labels

    scene_id, im_id = rig.ds.frames()[0]
    frame = rig.ds.frame(scene_id, im_id)
    labels = _labels(rig, scene_id, im_id)
    stamp = next_stamp()
    rgb, depth, info = frame_messages(frame, stamp)
    mask_rig.client.send(rgb, depth, info, numpy_to_image(labels, "16UC1", rgb.header), node=mask_rig.node)
    arrays = mask_rig.client.arrays_at(stamp)
    class_of = {o.obj_id: i + 1 for i, o in enumerate(rig.objects)}
    dets = offline(rig, frame, instances_from_labels(labels, class_of, min_area=100))
    assert dets, "the ground-truth labels give detections"
    assert_same_poses(arrays, dets, rig.objects)


@pytest.mark.parametrize("kind", ["empty", "tiny", "no depth under it"])
def test_empty_and_tiny_masks_give_no_pose_and_keep_the_node_running(rig, mask_rig, kind):
    frame = good_frame(rig)
    stamp = next_stamp()
    rgb, depth, info = frame_messages(frame, stamp)
    labels = np.zeros(frame.depth_m.shape, np.uint16)
    obj = rig.objects[0]
    if kind == "tiny":
        labels[10:13, 10:13] = obj.obj_id  # 9 px < min_area
    elif kind == "no depth under it":
        labels[0:20, 0:20] = obj.obj_id
        d = frame.depth_m.copy()
        d[0:20, 0:20] = 0.0
        depth = frame_messages(SimpleNamespace(rgb=frame.rgb, depth_m=d, K=frame.K), stamp)[1]
    mask_rig.client.send(rgb, depth, info, numpy_to_image(labels, "16UC1", rgb.header), node=mask_rig.node)
    arrays = mask_rig.client.arrays_at(stamp)
    assert all(len(m.poses) == 0 for m in arrays.values())
    time.sleep(0.3)
    assert stamp not in mask_rig.client.poses
    if kind == "no depth under it":
        st = mask_rig.client.status(obj.name, lambda s: "skipped" in s.message)
        assert st.level == b"\x01" and "valid depth" in st.message, st.message
    else:
        st = mask_rig.client.status("node", lambda s: values(s)["detections_last_frame"] == "0")
        assert st.level == b"\x00", st.message


# ---- lifecycle ----


def _lifecycle(client_node, target, transition=None):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    if transition is None:
        cli = client_node.create_client(GetState, f"/{target}/get_state")
        req = GetState.Request()
    else:
        cli = client_node.create_client(ChangeState, f"/{target}/change_state")
        req = ChangeState.Request(transition=Transition(id=getattr(Transition, f"TRANSITION_{transition.upper()}")))
    assert cli.wait_for_service(5.0)
    fut = cli.call_async(req)
    assert wait_for(fut.done, 30.0)
    client_node.destroy_client(cli)
    res = fut.result()
    return res.current_state.label if transition is None else res.success


@contextlib.contextmanager
def second_node(rig, name: str, prefix: str, *overrides):
    """Another PoseNode in the rig's context, on camera topics under ``prefix``, and a client of its own;
    both spun by the rig and destroyed afterwards. ``overrides``: more rclpy Parameters (checkpoint: the rig's)."""
    node = PoseNode(
        name,
        context=rig.ctx,
        parameter_overrides=[
            Parameter("checkpoint", value=str(rig.ckpt)),
            *(Parameter(f"{k}_topic", value=v) for k, v in camera_topics(prefix).items()),
            *overrides,
        ],
    )
    client = Client(rig.ctx, rig.names, prefix=prefix, node_name=name, tag=f"{name}_client")
    rig.spinner.add(node)
    rig.spinner.add(client.node)
    try:
        yield node, client
    finally:
        rig.spinner.executor.remove_node(node)
        rig.spinner.executor.remove_node(client.node)
        node.destroy_node()
        client.node.destroy_node()


def test_lifecycle_transitions_in_managed_mode(rig):
    with second_node(rig, "pose_node_managed", "/l", Parameter("managed", value=True), *OPEN_THRESHOLDS) as (
        node,
        client,
    ):
        c = client.node
        assert _lifecycle(c, "pose_node_managed") == "unconfigured"
        assert client.rgb.get_subscription_count() == 0
        assert _lifecycle(c, "pose_node_managed", "configure")
        assert _lifecycle(c, "pose_node_managed") == "inactive"
        assert client.rgb.get_subscription_count() == 0  # subscribes on activate only
        assert _lifecycle(c, "pose_node_managed", "activate")
        assert wait_for(lambda: client.rgb.get_subscription_count() > 0, 5)
        time.sleep(0.5)
        frame = good_frame(rig)
        stamp = next_stamp()
        client.send(*frame_messages(frame, stamp), node=node)
        client.arrays_at(stamp)
        assert _lifecycle(c, "pose_node_managed", "deactivate")
        assert _lifecycle(c, "pose_node_managed") == "inactive"
        assert wait_for(lambda: client.rgb.get_subscription_count() == 0, 5)
        assert _lifecycle(c, "pose_node_managed", "cleanup")
        assert _lifecycle(c, "pose_node_managed") == "unconfigured"
        assert _lifecycle(c, "pose_node_managed", "configure")  # and again, model reloaded
        assert _lifecycle(c, "pose_node_managed", "activate")
        assert _lifecycle(c, "pose_node_managed") == "active"


def test_configure_fails_with_a_reason_for_a_missing_checkpoint_or_unknown_object(rig, tmp_path):
    node = PoseNode(
        "pose_node_broken",
        context=rig.ctx,
        parameter_overrides=[Parameter("checkpoint", value=str(tmp_path / "nothing"))],
    )
    try:
        assert node.trigger_configure().name == "FAILURE"
        assert "no pose.pt" in node.config_error
    finally:
        node.destroy_node()
    node = PoseNode(
        "pose_node_broken2",
        context=rig.ctx,
        parameter_overrides=[Parameter("checkpoint", value=str(rig.ckpt)), Parameter("objects", value="duck,unicorn")],
    )
    try:
        assert node.trigger_configure().name == "FAILURE"
        assert "unicorn" in node.config_error
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="max_sigma"):
        PoseNode("pose_node_badparam", context=rig.ctx, parameter_overrides=[Parameter("max_sigma", value=3.0)])


# ---- a separate node process, as `ros2 run rgbd_pose pose_node` starts it ----


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_node_process_with_params_file_and_overrides_stops_on_a_signal_mid_frame(assets, sig):
    from rgbd_pose.resources import config_file, loopback_dds_env

    # its own domain: no clash with the rig's pose_node (nor with the other signal's run)
    domain = 1 + (int(DDS_ENV["ROS_DOMAIN_ID"]) + (50 if sig == signal.SIGTERM else 52)) % 100
    env = {**os.environ, **loopback_dds_env(domain), "PYTHONUNBUFFERED": "1"}
    cmd = [
        sys.executable,
        "-m",
        "pose_node.main",
        "--ros-args",
        "--params-file",
        str(config_file("pose_node.yaml")),
        "-p",
        f"checkpoint:={assets.ckpt}",
        "-p",
        "max_sigma:=1",
        "-p",
        "min_inlier_ratio:=0.0",
        "-p",
        "min_seg_score:=0.0",
        "-p",
        "min_confidence:=0.0",
        "-p",
        "max_instances:=1000",
        "-p",
        "objects:=duck,mug,bunny,teddy,lego,jenga,torus,cylinder",
        "-p",
        "mode:=detect",
        "-p",
        f"torch_threads:={torch.get_num_threads()}",  # the offline poses' threads: the same sums, bit for bit
        "-p",
        "publish_tf:=true",
        "-p",
        "tf_prefix:=xproc/",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    client = Client(ctx, assets.names, tag="xproc_client")
    spinner = Spinner(ctx, client.node)
    try:
        assert wait_for(lambda: client.rgb.get_subscription_count() > 0 or proc.poll() is not None, 60)
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(1.0)
        scene_id, im_id = assets.ds.frames()[0]
        frame = assets.ds.frame(scene_id, im_id)
        stamp = next_stamp()
        rgb, depth, info = frame_messages(frame, stamp, frame_id="xproc_optical")
        client.info.publish(info)
        time.sleep(0.3)
        client.send(rgb, depth, info)
        arrays = client.arrays_at(stamp, timeout=60)
        assert all(m.header.frame_id == "xproc_optical" for m in arrays.values())
        dets = offline(assets, frame)
        assert dets, "the frame gives detections to compare"
        assert_same_poses(arrays, dets, assets.objects)
        # vision_msgs and tf2_msgs across processes: the detections and their frames, as in-process
        assert_detections_match(
            SimpleNamespace(client=client, objects=assets.objects), stamp, arrays, dets, "xproc_optical", "xproc/"
        )
        n_objects = len({d.obj_id for d in dets})
        assert wait_for(lambda: len(client.covs.get(stamp, {})) == n_objects, 10), "pose_with_covariance per object"
        assert all(np.asarray(m.pose.covariance)[0] > 0 for m in client.covs[stamp].values())
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        infos = []  # latched across processes: this subscription comes long after the node's activation
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        client.node.create_subscription(VisionInfo, "/pose_node/object_info", infos.append, latched)
        assert wait_for(lambda: infos, 10) and os.path.isfile(infos[0].database_location)
        # ~/estimate across processes: the call waits in its own callback group while frames come in
        from std_srvs.srv import Trigger

        cli = client.node.create_client(Trigger, "/pose_node/estimate")
        assert cli.wait_for_service(10.0)
        fut = cli.call_async(Trigger.Request())
        time.sleep(0.3)
        asked = next_stamp()
        client.send(*frame_messages(frame, asked, frame_id="xproc_optical"))
        assert wait_for(fut.done, 60) and fut.result().success, fut.result()
        assert f"frame {asked / 1e9:.6f}" in fut.result().message
        # the signal while the next frame is in the pipeline: the worker abandons it at a stage boundary
        client.send(*frame_messages(frame, next_stamp(), frame_id="xproc_optical"))
        time.sleep(0.3)
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=30)
        exit_s = time.monotonic() - t0
    finally:
        spinner.stop()
        client.node.destroy_node()
        rclpy.shutdown(context=ctx)
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode in (0, -sig), out
    print(f"pose_node exited {exit_s:.2f} s after {sig.name}")
    assert exit_s < 2.0 + 1.0, f"{exit_s:.2f} s after {sig.name} (2 s required; 1 s for a loaded test machine)"


def test_node_process_exits_with_a_reason_on_a_bad_checkpoint(tmp_path):
    from rgbd_pose.resources import loopback_dds_env

    env = {**os.environ, **loopback_dds_env(1 + (int(DDS_ENV["ROS_DOMAIN_ID"]) + 51) % 100)}
    cmd = [sys.executable, "-m", "pose_node.main", "--ros-args", "-p", f"checkpoint:={tmp_path / 'missing'}"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "pose_node: configure failed:" in res.stderr and "no pose.pt" in res.stderr
    assert "Traceback" not in res.stderr + res.stdout, res.stderr  # a reason, not a crash
    bad = tmp_path / "aliases.yaml"  # rcl's parser refuses YAML aliases
    bad.write_text("/**:\n  ros__parameters:\n    a: &x 1\n    b: *x\n")
    cmd = [sys.executable, "-m", "pose_node.main", "--ros-args", "--params-file", str(bad)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "pose_node: cannot start:" in res.stderr and str(bad) in res.stderr, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    res = subprocess.run(
        [sys.executable, "-m", "pose_node.main", "--ros-args", "-p", "max_sigma:=5"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 1 and "max_sigma" in res.stderr and "1.0" in res.stderr, res.stderr


def test_the_readme_interface_tables_list_every_topic_and_service_the_node_offers(rig):
    """The graph's view of the configured node (publish_tf on) against the README's output table and service."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("**Outputs**", 1)[1].split("**Services**", 1)[0]
    documented = set(re.findall(r"^\| `([^`]+)` \|", table, flags=re.M))
    names = {o.name for o in rig.objects}

    def as_documented(topic: str) -> str:
        parts = topic.split("/")
        if topic.startswith("/pose_node/") and len(parts) == 4 and parts[2] in names:
            return f"~/<object>/{parts[3]}"
        return topic.replace("/pose_node/", "~/", 1)

    internal = {"/rosout", "/parameter_events", "~/transition_event"}  # every (lifecycle) node's
    node_name, ns = rig.node.get_name(), rig.node.get_namespace()
    published = {as_documented(t) for t, _ in rig.client.node.get_publisher_names_and_types_by_node(node_name, ns)}
    assert "~/detections" in published and "/tf" in published and "~/<object>/pose_with_covariance" in published
    assert published - internal == documented, (published - internal) ^ documented
    services = {s for s, _ in rig.client.node.get_service_names_and_types_by_node(node_name, ns)}
    ours = {
        s
        for s in services
        if not re.search(
            r"/(\w*parameter\w*|\w+_state|get_available_\w+|get_transition_graph|get_type_description)$", s
        )
    }
    assert ours == {"/pose_node/estimate", "/pose_node/reset"}
    said = readme.split("**Services**", 1)[1].split("\n\n", 1)[0]
    assert "`~/estimate`" in said and "`~/reset`" in said


def test_what_the_executor_visits_on_every_wake_up_stays_small(rig):
    """The node's publishers and subscriptions carry no event handlers (each a waitable the Python executor
    visits on every wake-up: 66 of them with ~30 publishers; on the subscriptions they kept the wait from
    blocking), and the inputs' callbacks are in a group that never refuses one (a refused one is handed out
    again at once): pose_node/executor.py, docs/node.md."""
    from rclpy.callback_groups import ReentrantCallbackGroup

    node = rig.node
    pubs = [p for p in node._outputs.all() if p is not None] + [node._diag_pub]
    assert len(pubs) > 10 and all(not p.event_handlers for p in pubs)
    assert node._subs and all(not s.event_handlers for s in node._subs)
    assert len(list(node.waitables)) <= 2  # rclpy's own publishers' (/rosout, /parameter_events)
    assert all(isinstance(s.callback_group, ReentrantCallbackGroup) for s in node._subs)


# ---- mode track (the default) ----


def test_track_mode_follows_a_static_scene_resets_and_redetects_a_lost_track(rig):
    """The default mode on a stream of one scene with fresh noise: detected once, then tracked (steady poses, the
    same ids); ~/reset makes the next frame a detection; a frame without the objects loses the tracks."""
    from std_srvs.srv import Trigger

    from model.offline.metrics import re
    from pose_node.params import BY_NAME

    thresholds = {n: BY_NAME[n].default for n in ("max_sigma", "min_inlier_ratio", "min_seg_score", "min_confidence")}
    # the stamps are the wall clock's: on a loaded machine the first detection alone can outlast the default
    # id_grace_s (1 s: new ids) and 8 frames redetect_period_s (2 s: a detection; 0.5 s while an instance is
    # unpublished, retried whatever the still gate: redetect_unpublished_tries), so none runs out here
    thresholds.update(redetect_period_s=600.0, redetect_unpublished_period_s=600.0, id_grace_s=600.0)
    with second_node(rig, "pose_node_track", "/tr", *(Parameter(k, value=v) for k, v in thresholds.items())) as (
        node,
        client,
    ):
        assert node.p("mode") == "track"
        assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"
        assert wait_for(lambda: client.rgb.get_subscription_count() > 0, 10)
        time.sleep(0.5)
        frame, rng = good_frame(rig), np.random.default_rng(5)

        def send():
            stamp = next_stamp()
            client.send(*frame_messages(noisy_frame(frame, rng), stamp), node=node)
            client.arrays_at(stamp)
            assert wait_for(lambda: stamp in client.detections, 10)
            return stamp, node.health.counts()

        stamps, counts = zip(*(send() for _ in range(8)), strict=True)
        assert counts[0]["frames_tracked"] == 0 and counts[-1]["frames_tracked"] == 7, counts[-1]
        ids = [sorted(d.id for d in client.detections[s].detections) for s in stamps]
        assert len(ids[0]) >= 2 and all(i == ids[0] for i in ids), ids
        # ~/<object>/pose while tracked: ICP settles the detection's pose over the first tracked frames, then it
        # stays within a couple of mm and degrees of the last frame's (no flip; the bench's medians: 0.17 mm, 0.29 deg)
        for name in client.poses[stamps[0]]:
            poses = [pose_to_matrix(client.poses[s][name].pose) for s in stamps[4:]]
            steps = [(np.linalg.norm(b[1] - a[1]), re(a[0], b[0])) for a, b in itertools.pairwise(poses)]
            assert max(m for m, _ in steps) < 0.002 and max(d for _, d in steps) < 3.0, (name, steps)
        # ~/reset: the next frame is detected, then tracking goes on
        cli = client.node.create_client(Trigger, "/pose_node_track/reset")
        assert cli.wait_for_service(5.0)
        fut = cli.call_async(Trigger.Request())
        assert wait_for(fut.done, 10) and fut.result().success and "track(s) dropped" in fut.result().message
        _, after_reset = send()
        assert after_reset["frames_tracked"] == counts[-1]["frames_tracked"]
        _, tracked_again = send()
        assert tracked_again["frames_tracked"] == after_reset["frames_tracked"] + 1
        # the objects gone (the floor alone, farther): every track is lost, the frame is detected, nothing follows
        empty = SimpleNamespace(**vars(frame))
        empty.depth_m = np.where(frame.depth_m > 0, np.float32(frame.depth_m.max()), 0).astype(np.float32)
        stamp = next_stamp()
        client.send(*frame_messages(empty, stamp), node=node)
        client.arrays_at(stamp)
        lost = node.health.counts()
        assert lost["tracks_lost"] >= len(ids[0]) and lost["frames_tracked"] == tracked_again["frames_tracked"]
