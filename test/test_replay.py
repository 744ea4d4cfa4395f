"""Replay: BOP scenes -> rosbag2 (both storages) -> replay-eval through pose_node, scored against ground truth."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from node_harness import demo_checkpoint, synthetic_scenes

from rgbd_pose.bags import START_NS, BagError, BagTopics, bag_from_bop, read_bag

BIN = Path(sys.executable).parent
# score every pose the network makes: the comparisons below need poses to compare, also those
# the publish thresholds would hide
OPEN = {"max_sigma": 1.0, "min_inlier_ratio": 0.0, "min_seg_score": 0.0, "min_confidence": 0.0}
MASKED = {**OPEN, "use_external_mask": True}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay_data")
    synthetic_scenes(root, scenes=1, images=4, seed=777)
    return root


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return demo_checkpoint()


@pytest.fixture(scope="module")
def bags(data, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for storage in ("mcap", "sqlite3"):
        out[storage] = root / f"bag_{storage}"
        bag_from_bop(data, out[storage], split="train", storage=storage, rate_hz=2.0, masks=True)
    return out


def cli(*args, timeout=300):
    return subprocess.run([str(BIN / "rgbd-pose"), *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_bop_to_bag_and_back(data, bags, storage):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    from model.offline.bop import BopDataset
    from msg_adapters import camera_info_to_intrinsics, depth_to_metres, image_to_numpy, stamp_to_ns

    ds = BopDataset(data, "train")
    frames = ds.frames()
    names = ["duck", "mug", "bunny", "teddy", "lego", "jenga", "torus", "cylinder"]
    b = read_bag(bags[storage], gt_names=names, mask=True)
    assert b.storage == storage
    stamps = b.rgb_stamps()
    assert stamps == [START_NS + i * 500_000_000 for i in range(len(frames))]  # 2 Hz, one stamp per frame
    by_kind = {}
    for m in b.messages:
        by_kind.setdefault(m.kind, []).append(m)
        assert m.log_ns == m.stamp_ns  # generated bags: log time = header stamp
    assert {k: len(v) for k, v in by_kind.items()} == {k: len(frames) for k in ("rgb", "depth", "camera_info", "mask")}
    from model.inference.objects import load_object_set
    from rgbd_pose.resources import config_file

    id_of = {o.name: o.obj_id for o in load_object_set(config_file("objects/demo.yaml"))}
    compared = 0
    for i, (scene_id, im_id) in enumerate(frames):
        f = ds.frame(scene_id, im_id)
        rgb = deserialize_message(by_kind["rgb"][i].raw, Image)
        depth = deserialize_message(by_kind["depth"][i].raw, Image)
        info = deserialize_message(by_kind["camera_info"][i].raw, CameraInfo)
        assert stamp_to_ns(rgb.header.stamp) == by_kind["rgb"][i].stamp_ns == stamp_to_ns(info.header.stamp)
        assert rgb.encoding == "rgb8" and depth.encoding == "16UC1" and rgb.header.frame_id == depth.header.frame_id
        assert np.array_equal(image_to_numpy(rgb), f.rgb)
        assert np.abs(depth_to_metres(depth) - f.depth_m).max() <= 0.0005 + 1e-6  # millimetres, rounded
        assert np.allclose(camera_info_to_intrinsics(info).K, f.K)
        labels = image_to_numpy(deserialize_message(by_kind["mask"][i].raw, Image))
        gts = ds.gt(scene_id, im_id)
        assert set(np.unique(labels)) - {0} <= {g.obj_id for g in gts}
        for name in names:
            want = [g for g in gts if g.obj_id == id_of[name]]
            got = b.ground_truth[name][stamps[i]]  # an (empty) array per object per frame
            assert len(got) == len(want)
            for (R, t), g in zip(got, want, strict=True):
                assert np.allclose(R, g.R_m2c, atol=1e-9) and np.allclose(t, g.t_m2c, atol=1e-12)
                compared += 1
    assert compared == sum(len(ds.gt(*f)) for f in frames) > 0, "every ground-truth pose came back from the bag"
    meta = yaml.safe_load((bags[storage] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage
    assert meta["message_count"] == sum(len(v) for v in by_kind.values()) + len(names) * len(frames)
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    assert topics["/camera/color/image_raw"]["type"] == "sensor_msgs/msg/Image"
    assert topics["/ground_truth/duck/poses"]["type"] == "geometry_msgs/msg/PoseArray"
    assert all(t["type_description_hash"].startswith("RIHS01_") for t in topics.values())


def test_missing_or_mistyped_topics_and_bad_arguments_are_clear_errors(data, bags, ckpt, tmp_path):
    with pytest.raises(BagError, match=r"no depth topic '/nope'.*it has .*/camera/color/image_raw \(sensor_msgs"):
        read_bag(bags["mcap"], BagTopics(depth="/nope"))
    with pytest.raises(
        BagError,
        match=r"rgb topic '/camera/color/camera_info' is sensor_msgs/msg/CameraInfo, "
        r"expected sensor_msgs/msg/Image",
    ):
        read_bag(bags["mcap"], BagTopics(rgb="/camera/color/camera_info"))
    with pytest.raises(BagError, match="not a rosbag2 folder"):
        read_bag(tmp_path)
    with pytest.raises(BagError, match="exists"):
        bag_from_bop(data, bags["mcap"], split="train")
    with pytest.raises(BagError, match="KEY=/topic"):
        BagTopics().with_overrides(["colour=/x"])
    # no ground truth in the bag under that prefix: named, with the way out
    out = cli(
        "replay-eval",
        bags["mcap"],
        "--checkpoint",
        ckpt,
        "--out",
        tmp_path / "o",
        "--mode",
        "in-process",
        "--gt-topic-prefix",
        "/elsewhere",
    )
    assert out.returncode == 2 and "no ground truth topics" in out.stderr and "--gt BOP_DIR" in out.stderr
    out = cli("replay-eval", bags["mcap"], "--checkpoint", ckpt, "--out", tmp_path / "o", "--topics", "rgb=/cam/x")
    assert out.returncode == 2 and "no rgb topic '/cam/x'" in out.stderr
    out = cli(
        "replay-eval",
        bags["mcap"],
        "--checkpoint",
        ckpt,
        "--out",
        tmp_path / "o",
        "--mode",
        "in-process",
        "--gt",
        data,
        "--gt-split",
        "train",
        "--param",
        "no_such_param=1",
    )
    assert out.returncode == 2 and "unknown pose_node parameter 'no_such_param'" in out.stderr


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_eval_in_process_writes_the_reports_and_gates(bags, ckpt, data, tmp_path, storage):
    args = ["replay-eval", bags[storage], "--checkpoint", ckpt, "--mode", "in-process"]
    for k, v in MASKED.items():
        args += ["--param", f"{k}={str(v).lower()}"]
    out = cli(*args, "--out", tmp_path / "a")
    assert out.returncode == 0, out.stderr
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    r = m["replay"]
    assert r["storage"] == storage and r["frames_in_bag"] == 4 and r["frames_answered"] == 4
    assert r["frames_dropped"] == 0 and r["latency_ms"]["p50"] > 0 and r["passed"] is None
    assert m["instances"] > 0 and m["per_object"]
    lines = (tmp_path / "a" / "results.csv").read_text().splitlines()
    assert lines[0].startswith("scene_id,im_id,obj_id,score,R,t,time")
    assert len(lines) > 1 and {int(x.split(",")[1]) for x in lines[1:]} <= {0, 1, 2, 3}
    assert all(x.startswith("0,") for x in lines[1:])
    assert (tmp_path / "a" / "accuracy_curves.png").stat().st_size > 0
    assert "| **mean** |" in (tmp_path / "a" / "metrics.md").read_text()
    # ground truth from the BOP split instead of the bag's topics: the same scores
    out = cli(*args, "--out", tmp_path / "b", "--gt", data, "--gt-split", "train")
    assert out.returncode == 0, out.stderr
    # (to rounding: the bag carries ground truth as quaternions)
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["mean"] == pytest.approx(m["mean"], rel=1e-12)
    # the CI gate: at the measured accuracy it passes, just above it fails with exit 1
    acc = m["mean"]["add_s_accuracy_0.1d"]
    assert cli(*args, "--out", tmp_path / "c", "--min-add", acc).returncode == 0
    # (--min-add takes any number: above an accuracy of 1.0 too, the gate fails)
    gated = cli(*args, "--out", tmp_path / "d", "--min-add", acc + 0.01)
    assert gated.returncode == 1 and "below --min-add" in gated.stderr
    assert json.loads((tmp_path / "d" / "metrics.json").read_text())["replay"]["passed"] is False


def _poses_by_frame(out_dir: Path) -> dict:
    rows = (out_dir / "results.csv").read_text().splitlines()[1:]
    per = {}
    for row in rows:
        _scene, i, obj, _score, R, t, _time = row.split(",")
        per.setdefault(int(i), []).append((int(obj), np.array(R.split(), float), np.array(t.split(), float)))
    return {i: sorted(v, key=lambda x: (x[0], tuple(x[2]))) for i, v in per.items()}


def _same_poses(a: list, b: list) -> bool:
    return len(a) == len(b) and all(
        oa == ob and np.allclose(Ra, Rb, atol=1e-5) and np.allclose(ta, tb, atol=1e-3)
        for (oa, Ra, ta), (ob, Rb, tb) in zip(a, b, strict=True)
    )


def _mean_over(data: Path, ckpt, out_dir: Path, frames) -> dict:
    """The "mean" metrics of OUT_DIR/results.csv scored over bag frames FRAMES only, as replay_eval scores them
    (over the frames answered), against the BOP ground truth the bags were made from."""
    from types import SimpleNamespace

    from model.inference.checkpoint import checkpoint_objects
    from model.offline.bop import BopDataset
    from model.offline.scoring import score_frame, summarise

    ds = BopDataset(data, "train")
    by_id = {o.obj_id: o for o in checkpoint_objects(ckpt)}
    poses = _poses_by_frame(out_dir)
    records = []
    for i in frames:
        dets = [
            SimpleNamespace(obj_id=obj, R_m2c=R.reshape(3, 3), t_m2c=t / 1000, sigma=None, degenerate=False)
            for obj, R, t in poses.get(i, [])
        ]
        records += score_frame(dets, ds.gt(*ds.frames()[i]), by_id, 0, i)
    return summarise(records, by_id, False, len(frames), 0.0)["mean"]


def test_node_and_in_process_realtime_and_fast_agree(data, bags, ckpt, tmp_path):
    from rgbd_pose.replay import replay_eval

    ref = replay_eval(bags["mcap"], ckpt, tmp_path / "ip_fast", mode="in-process", params=MASKED)
    node_fast = replay_eval(bags["sqlite3"], ckpt, tmp_path / "node_fast", mode="node", params=MASKED)
    node_rt = replay_eval(bags["mcap"], ckpt, tmp_path / "node_rt", mode="node", realtime=True, params=MASKED)
    ip_rt = replay_eval(bags["mcap"], ckpt, tmp_path / "ip_rt", mode="in-process", realtime=True, params=MASKED)
    # lockstep loses nothing; the node computes exactly what the in-process path computes
    assert node_fast["replay"]["frames_answered"] == 4 and node_fast["replay"]["frames_dropped"] == 0
    assert node_fast["mean"] == pytest.approx(ref["mean"], rel=1e-6, abs=1e-6)
    ref_poses = _poses_by_frame(tmp_path / "ip_fast")
    assert sorted(ref_poses) == [0, 1, 2, 3], "with the external masks every frame gives poses"
    # rescoring the reference's results.csv reproduces its metrics (to the CSV's rounding)
    assert _mean_over(data, ckpt, tmp_path / "ip_fast", range(4)) == pytest.approx(ref["mean"], rel=1e-6, abs=1e-6)
    # realtime (2 Hz bag): the node keeps up on most frames; whatever it answered is identical, and so are its
    # metrics, which score the frames it answered (each answered frame has poses, as in the reference)
    for name, m in (("node_rt", node_rt), ("ip_rt", ip_rt)):
        r = m["replay"]
        assert r["frames_answered"] >= 2 and r["frames_answered"] + r["frames_without_answer"] == 4, r
        got = _poses_by_frame(tmp_path / name)
        assert len(got) == r["frames_answered"], (name, sorted(got))
        assert all(_same_poses(got[i], ref_poses.get(i, [])) for i in got), name
        expected = _mean_over(data, ckpt, tmp_path / "ip_fast", sorted(got))
        assert m["mean"] == pytest.approx(expected, rel=1e-6, abs=1e-6), name
    node_poses = _poses_by_frame(tmp_path / "node_fast")
    assert sorted(node_poses) == sorted(ref_poses) and all(_same_poses(node_poses[i], ref_poses[i]) for i in ref_poses)
    assert node_fast["replay"]["latency_ms"]["p50"] > 0 and "pose_node.log" in {
        p.name for p in (tmp_path / "node_fast").iterdir()
    }


def test_custom_topic_names_as_recorded_by_ros2_bag_record(data, ckpt, tmp_path):
    from rgbd_pose.replay import replay_eval

    topics = BagTopics(
        rgb="/rs/color/image_raw",
        depth="/rs/depth/image_rect_raw",
        camera_info="/rs/color/info",
        gt_prefix="/truth",
        mask="/seg/labels",
    )
    bag = tmp_path / "custom"
    bag_from_bop(data, bag, split="train", topics=topics, max_frames=2, masks=True)
    m = replay_eval(bag, ckpt, tmp_path / "o", topics=topics, mode="in-process", params=MASKED)
    assert m["replay"]["frames_answered"] == 2 and m["instances"] > 0
    with pytest.raises(BagError, match="no rgb topic '/camera/color/image_raw'"):
        replay_eval(bag, ckpt, tmp_path / "o2", mode="in-process", params=MASKED)
    # an object subset: only those are published, so only those are scored
    some = replay_eval(
        bag, ckpt, tmp_path / "o3", topics=topics, mode="in-process", params={**MASKED, "objects": "duck,torus,lego"}
    )
    assert {v["name"] for v in some["per_object"].values()} <= {"duck", "torus", "lego"}
    with pytest.raises(ValueError, match="unknown pose_node parameter 'max_sigmaa'"):
        replay_eval(bag, ckpt, tmp_path / "o4", topics=topics, mode="node", params={"max_sigmaa": 0.4})


def _rerecord(src: Path, dst: Path, storage: str) -> None:
    """Rewrite a generated bag the way `ros2 bag record` of a RealSense leaves it: log time = receive
    time (after the stamp, jittered, depth sometimes logged before colour), depth stamped 3 ms after
    colour, CameraInfo on its own stamp."""
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import CameraInfo, Image

    from msg_adapters import ns_to_stamp, stamp_to_ns

    ts = get_typestore(Stores.ROS2_JAZZY)
    rng = np.random.default_rng(5)
    with (
        Reader(src) as r,
        Writer(
            dst, version=9, storage_plugin={"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        ) as w,
    ):
        conns = {c.topic: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in r.connections}
        rows = []
        for c, t, raw in r.messages():
            shift, cls = {
                "/camera/aligned_depth_to_color/image_raw": (3_000_000, Image),
                "/camera/color/camera_info": (1_000_000, CameraInfo),
            }.get(c.topic, (0, None))
            if cls is not None:
                msg = deserialize_message(bytes(raw), cls)
                msg.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) + shift)
                raw = serialize_message(msg)
            rows.append((t + shift + int(rng.integers(2_000_000, 30_000_000)), c.topic, bytes(raw)))
        for t, topic, raw in sorted(rows):
            w.write(conns[topic], t, raw)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_as_ros2_bag_record_leaves_it_replays_with_the_same_poses(bags, ckpt, tmp_path, storage):
    from rgbd_pose.replay import replay_eval

    rec = tmp_path / "recorded"
    _rerecord(bags["mcap"], rec, storage)
    b = read_bag(rec, mask=True)
    assert any(m.log_ns != m.stamp_ns for m in b.messages) and b.storage == storage
    replay_eval(bags["mcap"], ckpt, tmp_path / "ref", mode="in-process", params=MASKED)
    got = replay_eval(rec, ckpt, tmp_path / "rec", mode="in-process", params={**MASKED, "sync_slop": 0.01})
    assert got["replay"]["frames_answered"] == 4
    ref_poses, rec_poses = _poses_by_frame(tmp_path / "ref"), _poses_by_frame(tmp_path / "rec")
    assert sorted(ref_poses) == [0, 1, 2, 3], "with the external masks every frame gives poses"
    assert sorted(ref_poses) == sorted(rec_poses) and all(_same_poses(rec_poses[i], ref_poses[i]) for i in ref_poses)
    # with exact-stamp sync (slop 0) the 3 ms skew pairs nothing: every frame is unanswered, none is invented
    none = replay_eval(rec, ckpt, tmp_path / "exact", mode="in-process", params={**MASKED, "sync_slop": 0.0})
    assert none["replay"]["frames_answered"] == 0 and none["replay"]["frames_without_answer"] == 4
