"""pose_node under the faults a robot's camera and operators bring (docs/node.md, "Reliability").

Each case checks that the node stays alive and answers the next good frame, and that it
reports what happened: frames older than ``max_age_ms``, a camera that stops (``stale_after_s``),
a camera that restarts (topics gone and back, stamps jumping back), another resolution or other
intrinsics mid-stream, parameters set at a high rate while it processes, an image over
``max_image_pixels``, and a deactivate while a frame is in the pipeline. The process-level
cases (SIGTERM mid-frame) are in test_node.py.
"""

from __future__ import annotations

import array
import contextlib
import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from node_harness import demo_checkpoint, frame_messages, wait_for

rclpy = pytest.importorskip("rclpy")

import test_node  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from test_node import _set, good_frame, next_stamp, stamp_of, values  # noqa: E402

from model.inference.crops import scale_intrinsics  # noqa: E402
from model.inference.publish import read_chosen_thresholds  # noqa: E402
from msg_adapters import pose_to_matrix  # noqa: E402

assets, rig = test_node.assets, test_node.rig  # test_node.py's fixtures: a node in this process, a client


def _params(rig, **kv):
    results = _set(rig.client.node, rig.node.get_name(), kv)
    assert all(r.successful for r in results), [r.reason for r in results]


def _resized(frame, width, height):
    H, W = frame.depth_m.shape
    return SimpleNamespace(
        rgb=cv2.resize(frame.rgb, (width, height), interpolation=cv2.INTER_AREA),
        depth_m=cv2.resize(frame.depth_m, (width, height), interpolation=cv2.INTER_NEAREST_EXACT),
        K=scale_intrinsics(frame.K, width / W, height / H),
    )


def _translations(arrays) -> dict[str, np.ndarray]:
    return {n: pose_to_matrix(m.poses[0])[1] for n, m in arrays.items() if m.poses}


def test_a_frame_older_than_max_age_is_dropped_counted_and_reported(rig):
    frame = good_frame(rig)
    before = int(values(rig.client.status("node", lambda s: True))["frames_too_old"])
    old = time.time_ns() - 5_000_000_000  # 5 s ago; max_age_ms is 1000 by default
    rig.client.send(*frame_messages(frame, old), node=rig.node)
    st = rig.client.status("input", lambda s: "frame_too_old" in s.message, since=rig.client.sent)
    assert st.level == b"\x01" and "max_age_ms=1000" in st.message, st.message
    node = rig.client.status("node", lambda s: int(values(s)["frames_too_old"]) == before + 1)
    assert float(values(node)["frames_synchronised"]) >= before + 1
    good = next_stamp()
    rig.client.send(*frame_messages(frame, good), node=rig.node)
    rig.client.arrays_at(good)
    assert old not in rig.client.arrays and old not in rig.client.poses


def test_a_silent_camera_is_reported_within_stale_after_s_and_objects_stop_saying_ok(rig):
    _params(rig, stale_after_s=1.0)
    try:
        frame = good_frame(rig)
        stamp = next_stamp()
        rig.client.send(*frame_messages(frame, stamp), node=rig.node)
        rig.client.arrays_at(stamp)
        sent = time.monotonic()
        st = rig.client.status("node", lambda s: "no input" in s.message, timeout=10)
        waited = time.monotonic() - sent
        assert st.level == b"\x01"
        topics = rig.node.p("rgb_topic"), rig.node.p("depth_topic")  # as the node names them (relative)
        assert all(f"{t} (silent" in st.message for t in topics), st.message
        # WARN within stale_after_s + one diagnostics period (0.2 s), plus this machine's scheduling slack
        assert waited < 1.0 + 0.2 + 1.0, waited
        objects = [s for s in rig.client.diags[-1].status if not s.name.endswith((": node", ": input"))]
        assert objects and all(s.level == b"\x01" and "no input" in s.message for s in objects)
        again = next_stamp()
        rig.client.send(*frame_messages(frame, again), node=rig.node)
        rig.client.arrays_at(again)
        # from the send on: the frame's detection takes part of the 1 s before the node is silent again
        st = rig.client.status("node", lambda s: "no input" not in s.message, since=rig.client.sent)
        assert st.level == b"\x00", st.message
    finally:
        _params(rig, stale_after_s=2.0)


def test_a_camera_restart_topics_gone_and_back_and_stamps_jumping_back(rig):
    c = rig.client
    frame = good_frame(rig)
    ahead = time.time_ns() + 30_000_000_000  # the camera's clock was 30 s ahead before it restarted
    for k in range(12):  # colour images whose depth never came: they stay queued until a reset
        rgb, _, _ = frame_messages(frame, ahead + k * 33_000_000)
        c.rgb.publish(rgb)
    stamp = ahead + 12 * 33_000_000
    c.send(*frame_messages(frame, stamp), node=rig.node)
    c.arrays_at(stamp)
    resets = int(values(c.status("node", lambda s: True))["sync_resets"])
    # the driver goes away and comes back: publishers destroyed, new ones, stamps from the real clock
    for pub in (c.rgb, c.depth, c.info):
        c.node.destroy_publisher(pub)
    assert wait_for(lambda: rig.node.count_publishers(c.topics["rgb"]) == 0, 5)
    q = qos_profile_sensor_data
    c.rgb = c.node.create_publisher(Image, c.topics["rgb"], q)
    c.depth = c.node.create_publisher(Image, c.topics["depth"], q)
    c.info = c.node.create_publisher(CameraInfo, c.topics["camera_info"], q)
    _answering(rig.node, c)
    # the restarted camera streams: its first set is held (one set whose stamps jumped alike may be corrupted)
    # until the next one confirms the jump, then both are queued
    first, after = next_stamp(), next_stamp()
    _params(rig, max_age_ms=0.0)  # the second set waits in the mailbox while the first is processed
    try:
        c.send(*frame_messages(frame, first), node=rig.node)
        c.send(*frame_messages(frame, after), node=rig.node)
        c.arrays_at(after)
    finally:
        _params(rig, max_age_ms=1000.0)
    node = c.status("node", lambda s: int(values(s)["sync_resets"]) > resets)  # a status after the jump
    assert int(values(node)["sync_resets"]) == resets + 1


def test_resolution_and_intrinsics_change_mid_stream(rig):
    frame = good_frame(rig)
    full = next_stamp()
    rig.client.send(*frame_messages(frame, full), node=rig.node)
    t_full = _translations(rig.client.arrays_at(full))
    small = _resized(frame, 320, 240)
    half = next_stamp()
    rig.client.send(*frame_messages(small, half), node=rig.node)
    t_half = _translations(rig.client.arrays_at(half))
    common = sorted(set(t_full) & set(t_half))
    assert len(common) >= 2, (sorted(t_full), sorted(t_half))
    # the same scene through K scaled with the image: the same place, to the precision of the smaller image
    assert np.median([np.linalg.norm(t_full[n] - t_half[n]) for n in common]) < 0.02
    shifted = SimpleNamespace(rgb=frame.rgb, depth_m=frame.depth_m, K=frame.K.copy())
    shifted.K[0, 0] *= 1.05  # other intrinsics at the same resolution: the newest CameraInfo applies
    other = next_stamp()
    rig.client.send(*frame_messages(shifted, other), node=rig.node)
    rig.client.arrays_at(other)
    back = next_stamp()
    rig.client.send(*frame_messages(frame, back), node=rig.node)
    rig.client.arrays_at(back)


def test_parameters_set_at_a_high_rate_while_frames_are_processed(rig):
    changes = [  # (name, another value), (name, the rig's value)
        ("max_sigma", 0.9),
        ("max_sigma", 1.0),
        ("icp_iters", 2),
        ("icp_iters", 5),
        ("sync_slop", 0.03),
        ("sync_slop", 0.02),
        ("latency_window", 50),
        ("latency_window", 100),
        ("verify_top_k", 3),
        ("verify_top_k", 10),
        ("max_working_pixels", 640 * 480),
        ("max_working_pixels", 1280 * 960),
        ("min_seg_score", 0.1),
        ("min_seg_score", 0.0),
        ("diagnostics_period", 0.3),
        ("diagnostics_period", 0.2),
    ]
    stop, done, errors = threading.Event(), [0], []

    def hammer():
        k = 0
        while not stop.is_set():
            name, value = changes[k % len(changes)]
            try:
                assert rig.node.set_parameters([rclpy.parameter.Parameter(name, value=value)])[0].successful
            except Exception as exc:  # reported by the test below
                errors.append(exc)
            k += 1
            done[0] = k
            time.sleep(0.002)

    thread = threading.Thread(target=hammer, daemon=True)
    thread.start()
    try:
        frame = good_frame(rig)
        for _ in range(3):
            stamp = next_stamp()
            rig.client.send(*frame_messages(frame, stamp), node=rig.node)
            rig.client.arrays_at(stamp)
    finally:
        stop.set()
        thread.join(5)
    assert not errors, errors[:3]
    assert done[0] > 100  # hundreds of changes while three frames went through
    assert not any("internal_error" in s.message for a in rig.client.diags for s in a.status)
    _params(rig, **dict(changes[1::2]))  # each pair's second value is the rig's own: the hammer stopped anywhere


def test_an_image_over_max_image_pixels_is_refused_on_arrival_and_the_next_frame_is_answered(rig):
    frame = good_frame(rig)
    big = _resized(frame, 1280, 960)
    _params(rig, max_image_pixels=1280 * 960 - 1)
    try:
        before = int(values(rig.client.status("node", lambda s: True))["frames_synchronised"])
        stamp = next_stamp()
        rig.client.send(*frame_messages(big, stamp), node=rig.node)
        st = rig.client.status("input", lambda s: "image_too_large" in s.message, since=rig.client.sent)
        assert st.level == b"\x02" and "1280x960 exceeds max_image_pixels=1228799" in st.message, st.message
        good = next_stamp()
        rig.client.send(*frame_messages(frame, good), node=rig.node)
        rig.client.arrays_at(good)
        node = values(rig.client.status("node", lambda s: True))
        assert int(node["images_too_large"]) >= 2  # rgb and depth, each refused as it arrived
        assert int(node["frames_synchronised"]) == before + 1  # never queued, never synchronised
        assert stamp not in rig.client.arrays
    finally:
        _params(rig, max_image_pixels=4096 * 4096)


def test_a_frame_at_the_size_limit_is_answered_and_so_is_the_next_one(rig):
    frame = good_frame(rig)
    ref = next_stamp()
    rig.client.send(*frame_messages(frame, ref), node=rig.node)
    t_ref = _translations(rig.client.arrays_at(ref))
    big = _resized(frame, 4000, 3000)  # 12 Mpx, under max_image_pixels (4096 x 4096)
    stamp = next_stamp()
    _params(rig, max_age_ms=0.0)  # its ~60 MB can take over a second to arrive on a loaded 2-core machine
    try:
        rig.client.send(*frame_messages(big, stamp), node=rig.node)
        t_big = _translations(rig.client.arrays_at(stamp, timeout=60))
    finally:
        _params(rig, max_age_ms=1000.0)
    common = sorted(set(t_ref) & set(t_big))
    assert len(common) >= 2, (sorted(t_ref), sorted(t_big))
    assert np.median([np.linalg.norm(t_ref[n] - t_big[n]) for n in common]) < 0.01
    good = next_stamp()
    rig.client.send(*frame_messages(frame, good), node=rig.node)
    rig.client.arrays_at(good)


@contextlib.contextmanager
def held_in_pipeline(node, seconds: float):
    """Each frame of ``node`` waits ``seconds`` inside the pipeline (before the pose stage, after
    segmentation); yields the event set when a frame gets there."""
    pipeline = node._proc.pipeline
    real, entered = pipeline.estimate, threading.Event()

    def slow_estimate(*args, **kwargs):
        entered.set()
        time.sleep(seconds)
        return real(*args, **kwargs)

    pipeline.estimate = slow_estimate
    try:
        yield entered
    finally:
        pipeline.estimate = real


def _answering(node, client) -> None:
    """Wait until ``node`` subscribes to the client's camera topics (plus a settle for DDS matching)."""
    assert wait_for(lambda: client.rgb.get_subscription_count() and client.depth.get_subscription_count(), 10)
    time.sleep(0.5)


def test_deactivate_mid_frame_abandons_it_and_nothing_is_published_after(rig):
    node, c = rig.node, rig.client
    abandoned = int(values(c.status("node", lambda s: True))["frames_abandoned"])
    try:
        with held_in_pipeline(node, 1.0) as entered:
            stamp = next_stamp()
            c.send(*frame_messages(good_frame(rig), stamp), node=node)
            assert entered.wait(30)
            assert node.trigger_deactivate().name == "SUCCESS"
            deactivated = time.monotonic()
            time.sleep(2.0)
            assert stamp not in c.arrays and stamp not in c.poses
            c.status("node", lambda s: int(values(s)["frames_abandoned"]) == abandoned + 1)
            assert time.monotonic() - deactivated < 10
    finally:
        if node.state != "active":
            assert node.trigger_activate().name == "SUCCESS"
    _answering(node, c)
    good = next_stamp()
    c.send(*frame_messages(good_frame(rig), good), node=node)
    c.arrays_at(good)


def test_the_shutdown_transition_mid_frame_stops_the_worker_within_2_s(rig):
    with test_node.second_node(rig, "pose_node_shutdown", "/sd") as (node, client):
        assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"
        _answering(node, client)
        worker = node._worker
        with held_in_pipeline(node, 0.5) as entered:
            stamp = next_stamp()
            client.send(*frame_messages(good_frame(rig), stamp), node=node)
            assert entered.wait(30)
            t0 = time.monotonic()
            assert node.trigger_shutdown().name == "SUCCESS"
            assert time.monotonic() - t0 < 2.0 + 0.5  # the join's limit, and the transition's own work
        assert not worker.is_alive() and node.health.counts()["frames_abandoned"] == 1
        time.sleep(1.0)
        assert stamp not in client.arrays and stamp not in client.poses


def test_a_failed_configure_is_followed_by_a_good_one_once_the_checkpoint_is_there(rig, tmp_path):
    from rclpy.parameter import Parameter

    ckpt = tmp_path / "ckpt"
    with test_node.second_node(
        rig, "pose_node_retry", "/rt", Parameter("checkpoint", value=str(ckpt)), Parameter("managed", value=True)
    ) as (node, client):
        assert node.trigger_configure().name == "FAILURE" and "no pose.pt" in node.config_error
        mine = "pose_node_retry: node"
        st = client.status("node", lambda s: s.name == mine and s.level == b"\x02")
        assert "not configured" in st.message and "no pose.pt" in st.message
        ckpt.mkdir()
        for f in ("pose.pt", "seg.pt", "confidence.json"):
            (ckpt / f).symlink_to(rig.ckpt / f)
        assert node.trigger_configure().name == "SUCCESS" and node.config_error == ""
        assert node.trigger_activate().name == "SUCCESS"
        _answering(node, client)
        stamp = next_stamp()
        client.send(*frame_messages(good_frame(rig), stamp), node=node)
        client.arrays_at(stamp)
        assert client.status("node", lambda s: s.name == mine).level == b"\x00"


def test_run_time_sync_slop_diagnostics_period_and_latency_window_take_effect(rig):
    c = rig.client
    frame = good_frame(rig)
    rgb, depth, info = frame_messages(frame, stamp := next_stamp())
    depth.header.stamp = stamp_of(stamp + 30_000_000)  # 30 ms late; sync_slop 20 ms
    c.send(rgb, depth, info, node=rig.node)
    c.status("node", lambda s: "do not synchronise within sync_slop=0.02" in s.message, since=c.sent)
    assert stamp not in c.arrays
    _params(rig, sync_slop=0.05)
    try:
        rgb, depth, info = frame_messages(frame, stamp := next_stamp())
        depth.header.stamp = stamp_of(stamp + 30_000_000)
        c.send(rgb, depth, info, node=rig.node)
        c.arrays_at(stamp)  # inside the wider slop
    finally:
        _params(rig, sync_slop=0.02)
    _params(rig, diagnostics_period=0.5, latency_window=2)
    try:
        start = len(c.diags)
        time.sleep(3.0)
        with c.lock:
            n = sum(any(s.name.endswith(": node") for s in a.status) for a in c.diags[start:])
        assert 4 <= n <= 8, n  # ~6 in 3 s at 0.5 s (0.2 s before)
        for _ in range(3):
            c.send(*frame_messages(frame, s := next_stamp()), node=rig.node)
            c.arrays_at(s)
        assert rig.node._stats._latency.maxlen == 2 and len(rig.node._stats._latency) == 2  # the last 2 frames
        assert float(values(c.status("node", lambda s: True))["latency_p50_ms"]) > 0
    finally:
        _params(rig, diagnostics_period=0.2, latency_window=100)


# ---- on demand: ~/estimate (std_srvs/Trigger) and trigger_mode ----
def _estimate(rig, node_name=None):
    """Call ~/estimate without waiting: the future of its response."""
    from std_srvs.srv import Trigger

    cli = rig.client.node.create_client(Trigger, f"/{node_name or rig.node.get_name()}/estimate")
    assert cli.wait_for_service(5.0)
    return cli.call_async(Trigger.Request())


def test_estimate_answers_with_the_next_frame_and_trigger_mode_runs_only_asked_frames(rig):
    frame = good_frame(rig)
    # every frame runs; a call is answered by the next one, with what it published
    fut = _estimate(rig)
    time.sleep(0.3)
    stamp = next_stamp()
    rig.client.send(*frame_messages(frame, stamp), node=rig.node)
    assert wait_for(fut.done, 20)
    r = fut.result()
    assert r.success and f"frame {stamp / 1e9:.6f}" in r.message and "pose(s) published" in r.message, r.message
    published = sum(len(m.poses) for m in rig.client.arrays_at(stamp).values())
    assert published > 0 and r.message.split(":")[1].strip().startswith(f"{published} pose(s)"), r.message
    _params(rig, trigger_mode=True)
    try:
        idle = next_stamp()  # nobody asked: not processed, nothing published
        rig.client.send(*frame_messages(frame, idle), node=rig.node)
        time.sleep(2.0)
        assert idle not in rig.client.arrays and idle not in rig.client.poses
        fut = _estimate(rig)
        time.sleep(0.3)
        asked = next_stamp()
        rig.client.send(*frame_messages(frame, asked), node=rig.node)
        assert wait_for(fut.done, 20) and fut.result().success, fut.result()
        assert f"frame {asked / 1e9:.6f}" in fut.result().message
        assert rig.client.arrays_at(asked)  # published as usual
        # no frame comes: the call fails after trigger_timeout_s, naming it
        _params(rig, trigger_timeout_s=0.5)
        fut = _estimate(rig)
        assert wait_for(fut.done, 10)
        assert not fut.result().success and "trigger_timeout_s=0.5" in fut.result().message
    finally:
        _params(rig, trigger_mode=False, trigger_timeout_s=5.0)


def test_estimate_on_a_node_that_is_not_active_or_is_deactivated_says_so(rig):
    with test_node.second_node(rig, "pose_node_idle", "/idle") as (node, _client):
        assert node.state == "unconfigured"
        fut = _estimate(rig, "pose_node_idle")
        assert wait_for(fut.done, 10)
        assert not fut.result().success and "not active (state unconfigured)" in fut.result().message
        # a call waiting when the node is deactivated is answered then, not at its timeout
        assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"
        fut = _estimate(rig, "pose_node_idle")
        time.sleep(0.5)
        t0 = time.monotonic()
        assert node.trigger_deactivate().name == "SUCCESS"
        assert wait_for(fut.done, 3) and time.monotonic() - t0 < 3 < node.p("trigger_timeout_s")
        assert not fut.result().success and "deactivated" in fut.result().message


def test_instance_ids_stay_put_over_a_static_scene_with_fresh_sensor_noise(rig):
    frame = good_frame(rig)
    rng = np.random.default_rng(7)
    seen: dict[str, set[str]] = {}
    # frames here come seconds apart (each waits for its statuses), not at 30 Hz; and the shipped checkpoint's
    # publish thresholds, not the rig's 0: a detection at confidence ~0 (a bunny guessed on the teddy) lands
    # somewhere else each frame, a false detection rather than an object whose id should hold
    chosen = read_chosen_thresholds(demo_checkpoint())
    _params(rig, id_grace_s=30.0, **chosen)
    try:
        _noisy_stream(rig, frame, rng, seen)
    finally:
        _params(rig, id_grace_s=1.0, **{p.name: p.value for p in test_node.OPEN_THRESHOLDS if p.name in chosen})
    assert len(seen) >= 2, seen
    assert seen and all(len(ids) == 1 and "-1" not in ids for ids in seen.values()), seen


def _noisy_stream(rig, frame, rng, seen):
    for _ in range(4):
        noisy = SimpleNamespace(rgb=frame.rgb, K=frame.K, depth_m=frame.depth_m.copy())
        valid = noisy.depth_m > 0
        noisy.depth_m[valid] += rng.normal(0, 0.001, int(valid.sum())).astype(np.float32)  # 1 mm sensor noise
        stamp = next_stamp()
        rig.client.send(*frame_messages(noisy, stamp), node=rig.node)
        published = [n for n, m in rig.client.arrays_at(stamp).items() if m.poses]
        assert published, "the scene's objects are published"
        for name in published[:3]:
            st = rig.client.status(name, lambda s: "instance_id" in values(s))  # a frame's report, not "no input"
            seen.setdefault(name, set()).add(values(st)["instance_id"])


def test_qos_overrides_set_the_inputs_and_outputs_qos(rig):
    from rclpy.parameter import Parameter
    from rclpy.qos import ReliabilityPolicy

    rgb, depth = test_node.camera_topics("/qos")["rgb"], test_node.camera_topics("/qos")["depth"]
    overrides = [
        Parameter(f"qos_overrides.{rgb}.subscription.reliability", value="reliable"),
        Parameter(f"qos_overrides.{rgb}.subscription.depth", value=3),
        Parameter("qos_overrides./pose_node_qos/duck/poses.publisher.depth", value=2),
    ]
    with test_node.second_node(rig, "pose_node_qos", "/qos", *overrides) as (node, client):
        assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"

        def qos_of(topic, kind):
            infos = getattr(client.node, f"get_{kind}_info_by_topic")(topic)
            mine = [i for i in infos if i.node_name == "pose_node_qos"]
            assert len(mine) == 1, infos
            return mine[0].qos_profile

        # reliability as the graph sees it; the history depth is the endpoint's own (not discovered)
        assert wait_for(lambda: client.node.get_subscriptions_info_by_topic(rgb), 5)
        assert qos_of(rgb, "subscriptions").reliability == ReliabilityPolicy.RELIABLE
        assert qos_of(depth, "subscriptions").reliability == ReliabilityPolicy.BEST_EFFORT  # sensor data
        subs = {s.topic_name: s.qos_profile for s in node._subs}
        assert subs[rgb].depth == 3 and subs[depth].depth == 5
        poses = {name: pubs[1] for name, pubs in node._outputs.per_object.items()}
        assert poses["duck"].qos_profile.depth == 2 and poses["mug"].qos_profile.depth == 10
        assert node.get_parameter(f"qos_overrides.{rgb}.subscription.reliability").value == "reliable"


def test_the_relative_input_names_move_with_the_namespace_and_with_remapping(rig):
    """depth_image_proc's names: ``__ns`` and ``-r`` place the inputs, as for any ROS node."""
    from rclpy.parameter import Parameter

    from pose_node.node import PoseNode

    node = PoseNode(
        "pose_node_ns",
        namespace="/cam7",
        context=rig.ctx,
        cli_args=["--ros-args", "-r", "rgb/camera_info:=/elsewhere/info"],
        parameter_overrides=[Parameter("checkpoint", value=str(rig.ckpt))],
    )
    try:
        assert node.trigger_configure().name == "SUCCESS" and node.trigger_activate().name == "SUCCESS"
        mine = {s.topic_name for s in node._subs}
        assert mine == {"/cam7/rgb/image_rect_color", "/cam7/depth_registered/image_rect", "/elsewhere/info"}, mine
        graph = lambda: {n for n, _ in node.get_topic_names_and_types() if node.count_subscribers(n)}  # noqa: E731
        assert wait_for(lambda: mine <= graph(), 5)  # the graph sees them there too
    finally:
        node.destroy_node()


def test_malformed_messages_are_refused_in_their_callbacks_and_leave_the_pipeline_as_it_was(rig):
    """A refused message (or set) costs its callback and nothing else: the latest CameraInfo, the synchroniser's
    queues, the mailbox and the tracks stay as they were, and the next good frame is tracked, not detected."""
    import copy

    node, c = rig.node, rig.client
    # the waits below must not make the next frame a detection; the checkpoint's publish thresholds (-1), not the
    # rig's open ones: the tracks are the instances the node would publish, and a rough pose of a detection that no
    # threshold passes may be lost by the tracker (more of it in front of the depth than TrackConfig.max_free_space)
    _params(
        rig, mode="track", redetect_period_s=3600.0, redetect_unpublished_period_s=3600.0, min_seg_score=-1.0,
        min_confidence=-1.0,
    )  # fmt: skip
    try:
        frame = good_frame(rig)
        for _ in range(2):  # a detection, then a tracked frame: tracks to keep
            stamp = next_stamp()
            c.send(*frame_messages(frame, stamp), node=node)
            c.arrays_at(stamp)
        # the worker counts a frame after publishing it: the snapshot waits for the tracked frame's count
        assert wait_for(lambda: node.health.counts()["frames_tracked"] >= 1, 5)
        info, pending, held = node._infos.latest(), node._sync.pending(), node._sync.held()
        put, tracks, counts = node._slot.put_count, list(node._proc.tracks), node.health.counts()
        assert tracks, "the scene's objects are tracked"
        rgb, depth, good_info = frame_messages(frame, next_stamp())
        with c.lock:
            mark = len(c.diags)
        bad_info = copy.deepcopy(good_info)
        bad_info.k = [1e12, 0.0, 320.0, 0.0, 1e12, 240.0, 0.0, 0.0, 1.0]
        node._on_info(bad_info)
        bad_rgb, bad_depth = copy.deepcopy(rgb), copy.deepcopy(depth)
        bad_rgb.encoding = "yuv422"
        bad_depth.data = array.array("B", np.full(depth.height * depth.width, np.nan, np.float32).tobytes())
        node._on_image(0, bad_rgb)
        node._on_image(1, bad_depth)
        small = frame_messages(_resized(frame, 320, 240), next_stamp())[1]
        node._on_synced(rgb, small)  # sizes that differ: refused by the set's check, before the mailbox
        assert node._infos.latest() is info and node._sync.pending() == pending and node._sync.held() == held
        assert node._slot.put_count == put and node._proc.tracks == tracks
        after = node.health.counts()
        assert after["frames_rejected"] == counts["frames_rejected"] + 1  # the set; single messages are no frames
        causes = {
            "rejected_InvalidCameraInfoError",
            "rejected_UnsupportedEncodingError",
            "rejected_no_valid_depth",
            "rejected_ImageSizeMismatchError",
        }

        def reported() -> set[str]:  # the input statuses since the refusals (they may span two periods)
            with c.lock:
                arrays = c.diags[mark:]
            return {kv.key for a in arrays for st in a.status if st.name.endswith(": input") for kv in st.values}

        assert wait_for(lambda: causes <= reported(), 5), reported()
        good = next_stamp()
        c.send(*frame_messages(frame, good), node=node)
        c.arrays_at(good)
        # followed, not detected again (counted after it is published)
        assert wait_for(lambda: node.health.counts()["frames_tracked"] == counts["frames_tracked"] + 1, 5)
    finally:
        _params(
            rig, mode="detect", redetect_period_s=2.0, redetect_unpublished_period_s=0.5, min_seg_score=0.0,
            min_confidence=0.0,
        )  # fmt: skip
