"""The YCB-Video object set (config/objects/ycbv.yaml): its symmetries against its meshes, and the
commands and the node with it.

The meshes are not part of the package (third-party scans): the symmetry and hull tests read them from
$RGBD_POSE_YCBV_MESHES, or from ../shared/objects/ycbv beside the repository, and are skipped where
neither exists. The rest run everywhere, on stand-in PLYs of the set's file names.
"""

import os
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from model.inference.objects import ObjectSetError, load_object_set, resolved_object_set
from rgbd_pose.resources import config_file

YCBV = config_file("objects/ycbv.yaml")
MESHES = Path(os.environ.get("RGBD_POSE_YCBV_MESHES", Path(__file__).resolve().parents[2] / "shared/objects/ycbv"))
needs_meshes = pytest.mark.skipif(
    not (MESHES / "002_master_chef_can.ply").is_file(),
    reason=f"the YCB-Video meshes are third-party and not at {MESHES} (set RGBD_POSE_YCBV_MESHES)",
)

# A declared symmetry maps the surface onto itself to within these fractions of the diameter
# (mean, and 95th percentile of the point-to-surface distance): the rule config/objects/ycbv.yaml states.
MAX_MEAN, MAX_P95 = 0.025, 0.06
# YCB-Video's ADD(-S) protocol scores these with ADD-S
PROTOCOL_ADD_S = {"bowl", "wood_block", "large_clamp", "extra_large_clamp", "foam_brick"}


@pytest.fixture(scope="module")
def objects():
    return {o.name: o for o in load_object_set(YCBV, mesh_dir=MESHES)}


@pytest.fixture(scope="module")
def stand_ins(tmp_path_factory):
    """A folder of geometry-only PLYs named as config/objects/ycbv.yaml names the meshes (boxes of 6-15 cm)."""
    root = tmp_path_factory.mktemp("ycbv_stand_ins")
    for k, name in enumerate(re.findall(r"mesh: (\S+\.ply)", YCBV.read_text())):
        trimesh.creation.box((0.06 + 0.004 * k, 0.08, 0.15 - 0.003 * k)).export(str(root / name))
    return root


def _turns():
    """Half and quarter turns about each model axis (4 x 4)."""
    out = []
    for axis in np.eye(3):
        for deg in (90, 180, 270):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
            out.append(T)
    return out


def _error(obj, transforms):
    """(mean, 95th percentile) point-to-surface distance per transform, as fractions of the diameter."""
    d = obj.surface_distance(transforms) / obj.diameter
    return d.mean(1), np.percentile(d, 95, axis=1)


@needs_meshes
def test_ids_names_and_meshes_are_ycb_videos(objects):
    files = sorted(p.name for p in MESHES.glob("*.ply"))
    assert len(objects) == 21 == len(files)
    for (name, o), f in zip(sorted(objects.items(), key=lambda kv: kv[1].obj_id), files, strict=True):
        assert o.mesh_path.name == f, f"id {o.obj_id}: {o.mesh_path.name} is not the {o.obj_id}th mesh {f}"
        assert f.endswith(f"_{name}.ply"), f"{name}: named unlike its mesh {f}"
        assert re.fullmatch(r"[a-z][a-z0-9_]*", name)
    assert [o.obj_id for o in sorted(objects.values(), key=lambda o: o.obj_id)] == list(range(1, 22))
    for o in objects.values():  # the model frame: bounding-box centre at the origin, metres
        np.testing.assert_allclose((o.vertices.min(0) + o.vertices.max(0)) / 2, 0, atol=1e-9)
        assert 0.08 < o.diameter < 0.35, f"{o.name}: diameter {o.diameter} m"


@needs_meshes
def test_declared_symmetries_map_the_mesh_onto_itself(objects):
    checked = 0
    for o in objects.values():
        transforms = o.symmetry_transforms(step_deg=45)[1:]
        if not transforms:
            continue
        mean, p95 = _error(o, transforms)
        for T, m, p in zip(transforms, mean, p95, strict=True):
            assert m <= MAX_MEAN and p <= MAX_P95, (
                f"{o.name}: {T[:3, :3].round(2).tolist()} leaves {1000 * m * o.diameter:.1f} mm mean, "
                f"{1000 * p * o.diameter:.1f} mm at the 95th percentile (diameter {1000 * o.diameter:.0f} mm)"
            )
            checked += 1
    assert checked >= 60


@needs_meshes
def test_no_undeclared_quarter_or_half_turn_passes_the_rule(objects):
    """The converse: an object that declares no symmetry has none by the same rule (the bleach
    bottle's half turn about z: 1.8% mean but 6.5% at the 95th percentile, its nozzle), so ADD does
    not call its right poses wrong. The rule itself fails on what it must: a box's quarter turns."""
    for o in objects.values():
        if o.symmetries_discrete or o.continuous_axis is not None:
            continue
        mean, p95 = _error(o, _turns())
        passing = (mean <= MAX_MEAN) & (p95 <= MAX_P95)
        assert not passing.any(), f"{o.name}: an undeclared turn maps it onto itself ({mean.min():.3f})"
    mean, p95 = _error(objects["cracker_box"], _turns())
    assert ((mean > MAX_MEAN) | (p95 > MAX_P95)).sum() == 6  # quarter turns fail, half turns pass


@needs_meshes
def test_discrete_symmetries_form_a_group(objects):
    for o in objects.values():
        group = [np.eye(4)] + [np.asarray(T) for T in o.symmetries_discrete]
        for A in group:
            for B in group:
                assert any(np.allclose(A @ B, C, atol=1e-6) for C in group), f"{o.name}: not closed"


@needs_meshes
def test_the_ycbv_protocols_add_s_objects_are_scored_with_add_s(objects):
    assert {n for n, o in objects.items() if o.symmetric} >= PROTOCOL_ADD_S
    assert objects["large_clamp"].add_s and not objects["large_clamp"].symmetries_discrete
    assert not any(objects[n].symmetric for n in ("mug", "banana", "power_drill", "scissors", "pitcher_base"))


def test_meshes_are_read_from_the_directory_passed(stand_ins, tmp_path):
    with pytest.raises(ObjectSetError, match=r"002_master_chef_can.ply.*--meshes DIR"):
        load_object_set(YCBV)
    out = resolved_object_set(YCBV, stand_ins, tmp_path / "ycbv.yaml")
    objs = load_object_set(out, names=["mug", "bowl"])
    assert [o.mesh_path for o in objs] == [stand_ins.resolve() / "024_bowl.ply", stand_ins.resolve() / "025_mug.ply"]
    assert objs[0].continuous_axis is not None  # symmetries survive the rewrite


def test_without_a_mesh_directory_relative_meshes_stay_next_to_their_yaml(tmp_path):
    # the demo set names its cylinder relative to the YAML and the others by pybullet_data:
    demo = Path(config_file("objects/demo.yaml")).resolve()
    out = resolved_object_set(demo, None, tmp_path / "work" / "objects.yaml")
    objs = {o.name: o for o in load_object_set(out)}
    assert objs["cylinder"].mesh_path == demo.parent / "meshes" / "cylinder.obj"
    assert "pybullet_data:duck.obj" in out.read_text()  # kept portable, not expanded


@pytest.mark.parametrize(
    "entry, message",
    [
        ("{id: 1, name: a, mesh: 025_mug.ply, metric: adds}", "metric must be add or add_s"),
        ("{id: 1, name: a, mesh: 024_bowl.ply, metric: add, symmetry: {continuous_axis: [0, 0, 1]}}", "contradicts"),
    ],
)
def test_metric_key_errors(stand_ins, tmp_path, entry, message):
    f = tmp_path / "set.yaml"
    f.write_text(f"objects: [{entry}]\n")
    with pytest.raises(ObjectSetError, match=message):
        load_object_set(f, mesh_dir=stand_ins)


@needs_meshes
def test_a_checkpoint_carries_the_meshes_convex_hulls_not_the_meshes(objects):
    """The YCB meshes are not the package's to ship: a checkpoint's marker mesh is each one's convex hull."""
    from model.inference.checkpoint import object_meta

    for o, e in zip(objects.values(), object_meta(list(objects.values())), strict=True):
        v = e["mesh_vertices"].numpy()
        assert len(v) < len(o.vertices) and e["mesh_faces"].shape[1] == 3, o.name
        hull = trimesh.Trimesh(v, e["mesh_faces"].numpy(), process=False)
        assert hull.is_convex and hull.volume >= 0.99 * trimesh.Trimesh(o.vertices, o.faces).convex_hull.volume
        assert len(e["model_points"]) == 1000  # the metrics' points, sampled from the mesh itself


def test_pose_node_publishes_each_of_the_21_objects_on_its_own_topics(stand_ins, tmp_path):
    """The node's interface with a YCB-Video checkpoint (untrained networks: the topics, not the accuracy)."""
    rclpy = pytest.importorskip("rclpy")
    from node_harness import wait_for
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from model import build_pose_net, build_seg_net
    from model.inference.checkpoint import object_meta, save_pose_checkpoint, save_seg_checkpoint
    from pose_node.node import PoseNode

    ordered = load_object_set(YCBV, mesh_dir=stand_ins)
    save_pose_checkpoint(tmp_path / "pose.pt", build_pose_net("lite", n_objects=21), object_meta(ordered))
    seg = build_seg_net("lite", n_classes=22, depth_input="normals", normal_window=3, input_focal=360.0)
    save_seg_checkpoint(tmp_path / "seg.pt", seg, [o.obj_id for o in ordered])
    ctx = Context()
    rclpy.init(context=ctx)
    params = [Parameter("checkpoint", value=str(tmp_path)), Parameter("min_confidence", value=0.0)]  # no calibration
    # a name of its own: the graph's lookup by name must not find another test's pose_node in the same domain
    node = PoseNode(NODE, context=ctx, parameter_overrides=params)
    try:
        assert node.trigger_configure().name == "SUCCESS", node.config_error
        suffixes = ("pose", "poses", "pose_with_covariance")
        wanted = {f"/{NODE}/{o.name}/{s}" for o in ordered for s in suffixes} | {f"/{NODE}/detections"}
        wait_for(lambda: wanted <= _publishers(node), 15.0)  # the graph learns of its own writers by discovery
        topics = _publishers(node)
        for o in ordered:
            for suffix in suffixes:
                assert f"/{NODE}/{o.name}/{suffix}" in topics, (o.name, suffix)
        assert f"/{NODE}/detections" in topics
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


NODE = "pose_node_ycbv"


def _publishers(node) -> set[str]:
    return {t for t, _ in node.get_publisher_names_and_types_by_node(NODE, "/")}


def test_commands_take_the_mesh_directory(stand_ins, tmp_path, capsys):
    from rgbd_pose.cli import main

    args = ["synth", "--objects", str(YCBV), "--out", str(tmp_path / "d"), "--scenes", "1", "--images-per-scene", "1"]
    small = ["--width", "160", "--height", "120", "--workers", "1"]
    assert main([*args, *small]) == 2
    assert "--meshes DIR" in capsys.readouterr().err
    assert main([*args, *small, "--meshes", str(stand_ins)]) == 0
    assert len(list((tmp_path / "d" / "models").glob("obj_*.ply"))) == 21
    assert list((tmp_path / "d" / "train" / "000000" / "rgb").glob("*.png"))


SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "ycbv"


def test_the_shipped_checkpoint_is_the_sets_and_pose_node_runs_it():
    """checkpoints/ycbv (made by rgbd-pose fit): at most 30 MB, the set's 21 objects in id order, a fitted
    confidence, and pose_node configures it by its relative path (its own calibration, no override)."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from model.inference.checkpoint import checkpoint_objects
    from pose_node.node import PoseNode

    assert sum(f.stat().st_size for f in SHIPPED.iterdir()) <= 30e6
    names = [o.name for o in checkpoint_objects(SHIPPED)]
    assert [o.obj_id for o in checkpoint_objects(SHIPPED)] == list(range(1, 22))
    assert names[0] == "master_chef_can" and names[-1] == "foam_brick" and len(set(names)) == 21
    assert (SHIPPED / "confidence.json").is_file() and (SHIPPED / "fit_report.md").is_file()
    ctx = Context()
    rclpy.init(context=ctx)
    node = PoseNode("pose_node", context=ctx, parameter_overrides=[Parameter("checkpoint", value="checkpoints/ycbv")])
    try:
        assert node.trigger_configure().name == "SUCCESS", node.config_error
        assert [o.name for o in node.published_objects] == names
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
