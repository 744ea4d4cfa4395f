"""Inference options of PosePipeline: precision (autocast), channels_last, compile's batch padding, CUDA path."""

import numpy as np
import pytest
import torch

from model.inference.config import InferenceOptions, PipelineConfig
from model.inference.crops import mask_box
from model.inference.pipeline import PosePipeline
from model.inference.segnet import Instance
from pose_node.install import resolve_checkpoint
from rgbd_pose.bench import bench_frame

CFG = PipelineConfig.paper(verify_top_k=10, icp_iters=5, depth_gate=0.5)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture(scope="module")
def frame():
    """The benchmark frame (8 objects; cached, so the GPU machine needs no pybullet), 5 of its objects."""
    f, masks = bench_frame()
    return f, [(o, m) for o, m in masks if m.sum() > 50][:5]


def pipeline(device="cpu", **options) -> PosePipeline:
    return PosePipeline.from_checkpoint(
        resolve_checkpoint(), CFG, device, InferenceOptions(**options), confidence=False
    )


def run(pipe, frame):
    f, masks = frame
    row = {o: i for i, o in enumerate(pipe.obj_ids)}
    instances = [Instance(row[o] + 1, m, mask_box(m), 1.0, int(m.sum())) for o, m in masks]
    dets, _ = pipe.estimate(f.rgb, f.depth_m, f.K, instances)
    return dets, pipe.segment(f.rgb, f.depth_m, f.K)


def test_bad_options_are_refused_by_name():
    with pytest.raises(ValueError, match="precision"):
        pipeline(precision="int8")
    with pytest.raises(ValueError, match="fp16 needs CUDA"):
        pipeline(precision="fp16")
    with pytest.raises(ValueError, match="compile"):
        pipeline(compile="fastest")


def test_channels_last_gives_the_same_poses(frame):
    ref, ref_seg = run(pipeline(), frame)
    got, got_seg = run(pipeline(channels_last=True), frame)
    assert len(ref) == len(got) >= 4
    for a, b in zip(ref, got, strict=True):
        assert a.anchor == b.anchor and np.allclose(a.t_m2c, b.t_m2c, atol=1e-4)
    assert [(i.class_id, i.area) for i in ref_seg] == [(i.class_id, i.area) for i in got_seg]


def test_bf16_runs_the_networks_only_and_stays_close(frame):
    pipe = pipeline(precision="bf16")
    ref, _ = run(pipeline(), frame)
    got, seg = run(pipe, frame)
    assert len(ref) == len(got)
    for d in got:  # what leaves the pipeline is float, whatever the networks ran in
        assert d.R_m2c.dtype == np.float64 and np.allclose(d.R_m2c @ d.R_m2c.T, np.eye(3), atol=1e-5)
    dt = [np.linalg.norm(a.t_m2c - b.t_m2c) for a, b in zip(ref, got, strict=True)]
    assert np.median(dt) < 0.002, dt  # bf16 may tip an anchor choice, not the centre
    assert seg, "the bf16 SegNet still finds the objects"


def test_compile_pads_the_batch_to_a_power_of_two_and_returns_only_the_real_rows(frame, monkeypatch):
    monkeypatch.setattr(torch.nn.Module, "compile", lambda self, **kw: None)  # padding only: compiling takes minutes
    padded = pipeline(compile="default")
    seen = []
    predict = padded.pose_net.predict
    monkeypatch.setattr(padded.pose_net, "predict", lambda *a: seen.append(a[0].shape[0]) or predict(*a))
    ref, _ = run(pipeline(), frame)
    got, _ = run(padded, frame)
    assert len(ref) == len(got) and seen[0] == 1 << (len(ref) - 1).bit_length() and seen[0] > len(ref)
    for a, b in zip(ref, got, strict=True):
        assert a.anchor == b.anchor and np.allclose(a.t_m2c, b.t_m2c, atol=1e-4)


@cuda
@pytest.mark.parametrize(
    "options", [{}, {"precision": "fp16", "channels_last": True}, {"precision": "bf16", "channels_last": True}]
)
def test_cuda_pipeline_matches_cpu(frame, options):
    ref, _ = run(pipeline(), frame)
    got, seg = run(pipeline("cuda", **options), frame)
    assert len(ref) == len(got) and seg
    dt = [np.linalg.norm(a.t_m2c - b.t_m2c) for a, b in zip(ref, got, strict=True)]
    assert np.median(dt) < (5e-4 if not options else 0.002), dt  # fp32 on CUDA: TF32 convolutions


def test_warm_up_detects_a_made_up_frame_and_changes_nothing(frame):
    """pose_node's configure step (``warm_up``): the poses of a real frame afterwards are those without it."""
    cold, warm = pipeline(), pipeline()
    before = dict(warm.last_timings)
    assert warm.warm_up() > 0 and warm.last_timings == before
    (a, seg_a), (b, seg_b) = run(cold, frame), run(warm, frame)
    assert len(a) == len(b) >= 3 and [i.box for i in seg_a] == [i.box for i in seg_b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x.t_m2c, y.t_m2c, atol=1e-6)
        np.testing.assert_allclose(x.R_m2c, y.R_m2c, atol=1e-5)
    # a pipeline of external masks (no segmentation network) warms up its pose stage alone
    warm.seg_net = None
    assert warm.warm_up() > 0
