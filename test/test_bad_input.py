"""Malformed input is refused cheaply, before it can replace anything, and costs no good frame.

Fast cases (no DDS): the callbacks' layout check (msg_adapters.check_image) and the node's message, set and
CameraInfo checks (FrameProcessor), depth outside its range as invalid pixels without a numpy warning, the
surface normals on such depth. The slow case runs a pose_node process against a 20 Hz stream with every
other set malformed, and 39 of 40, beside an all-valid control in the same run (rgbd_pose/bad_input.py).
"""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo

from msg_adapters import (
    MIN_DEPTH_M,
    DataLengthError,
    EmptyImageError,
    ImageSizeMismatchError,
    InvalidCameraInfoError,
    StepError,
    UnsupportedEncodingError,
    camera_info_to_intrinsics,
    check_image,
    decode_rgbd_frame,
    depth_in_metres,
    depth_valid_pixels,
    intrinsics_to_camera_info,
    numpy_to_image,
)
from pose_node.params import default_params
from pose_node.processing import FrameProcessor, InputProblem

K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


class _NoBuffer:
    """``data`` with a length and nothing else: a check that reads a pixel fails on it."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n


def _checks(**params) -> FrameProcessor:
    """A FrameProcessor's input checks without its checkpoint (they read parameters only)."""
    proc = object.__new__(FrameProcessor)
    proc.get = default_params(params)
    return proc


@pytest.mark.parametrize(
    "role, encoding, fails",
    [
        ("rgb", "rgb8", None),
        ("rgb", "mono16", None),
        ("rgb", "32FC1", UnsupportedEncodingError),
        ("rgb", "yuv422", UnsupportedEncodingError),
        ("depth", "16UC1", None),
        ("depth", "mono8", UnsupportedEncodingError),
        ("depth", "rgb8", UnsupportedEncodingError),
        ("mask", "mono8", None),
        ("mask", "32FC1", UnsupportedEncodingError),
    ],
)
def test_check_image_takes_the_encodings_of_each_role(role, encoding, fails):
    px = {"rgb8": 3, "mono16": 2, "32FC1": 4, "16UC1": 2, "mono8": 1, "yuv422": 2}[encoding]
    # O(1): the layout alone, never a pixel (a rosbags-style message: any object with these fields)
    msg = SimpleNamespace(width=640, height=480, encoding=encoding, step=640 * px, data=_NoBuffer(480 * 640 * px))
    if fails is None:
        check_image(msg, role)
    else:
        with pytest.raises(fails, match=repr(encoding)):
            check_image(msg, role)


def test_check_image_names_size_step_and_length_problems():
    def msg(w=64, h=48, step=192, n=48 * 192):
        return SimpleNamespace(width=w, height=h, encoding="rgb8", step=step, data=_NoBuffer(n))

    check_image(msg(), "rgb")
    with pytest.raises(EmptyImageError, match="0x48"):
        check_image(msg(w=0, step=0, n=0), "rgb")
    with pytest.raises(StepError, match=r"Image\.step=191"):
        check_image(msg(step=191, n=48 * 191), "rgb")
    with pytest.raises(DataLengthError, match=r"len\(Image\.data\)=100"):
        check_image(msg(n=100), "rgb")
    with pytest.raises(DataLengthError, match=r"len\(Image\.data\)=0"):
        check_image(msg(n=0), "rgb")


def test_depth_out_of_range_is_invalid_counted_and_warns_nothing():
    raw = np.array([[np.nan, np.inf, -np.inf, 0.0, -0.5, 1e-40, 1e9, 5.0, 0.75, MIN_DEPTH_M]], np.float32)
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        d = depth_in_metres(numpy_to_image(raw, "32FC1"), max_m=4.0)
        assert depth_valid_pixels(numpy_to_image(raw, "32FC1"), 4.0) == 2
        # on every 2nd row and column (0.75 m at column 8 is on it, MIN_DEPTH_M at 9 is not): a lower bound
        assert depth_valid_pixels(numpy_to_image(raw, "32FC1"), 4.0, stride=2) == 1
        swapped = depth_in_metres(numpy_to_image(raw, "32FC1", is_bigendian=True), max_m=4.0)
    np.testing.assert_array_equal(d.depth_m, np.array([[0, 0, 0, 0, 0, 0, 0, 0, 0.75, MIN_DEPTH_M]], np.float32))
    assert d.out_of_range == 4  # -0.5, 1e-40, 1e9, 5 m; NaN, +-inf and 0 are "no return", not out of range
    np.testing.assert_array_equal(swapped.depth_m, d.depth_m)
    mm = np.array([[0, 1, 4000, 4001, 65535]], np.uint16)
    d16 = depth_in_metres(numpy_to_image(mm, "16UC1"), max_m=4.0)
    np.testing.assert_allclose(d16.depth_m, [[0, 0.001, 4.0, 0, 0]], rtol=1e-6)
    assert d16.out_of_range == 2 and depth_valid_pixels(numpy_to_image(mm, "16UC1"), 4.0) == 2


def test_decode_counts_out_of_range_depth_and_the_normals_stay_finite():
    from model.inference.segnet import depth_normals

    depth = np.full((48, 64), 0.8, np.float32)
    depth[:, :20] = 1e9
    depth[5, 30] = -3.0
    rgb = numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8")
    frame = decode_rgbd_frame(rgb, numpy_to_image(depth, "32FC1"), intrinsics_to_camera_info(K, 64, 48), False, 10.0)
    assert frame.depth_out_of_range == 48 * 20 + 1
    assert frame.depth_m[:, :20].max() == 0 and frame.depth_m[5, 30] == 0
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        for window in (0, 3):
            n = depth_normals(frame.depth_m, K, window=window)
            assert np.isfinite(n).all()
            # unclipped 1e9 m depth and a focal length of 1e12 (what reached the normals before): still no warning
            n = depth_normals(depth, np.diag([1e12, 1e12, 1.0]), window=window)
            assert np.isfinite(n).all()


def test_camera_info_checks_refuse_what_no_camera_has_and_ignore_unknown_distortion():
    good = intrinsics_to_camera_info(K, 64, 48)
    camera_info_to_intrinsics(good)
    for value in (0.0, float("nan"), float("inf"), 1e12):
        bad = intrinsics_to_camera_info(K, 64, 48)
        bad.k = [value] * 9
        with pytest.raises(InvalidCameraInfoError):
            camera_info_to_intrinsics(bad)
    huge = intrinsics_to_camera_info(K, 64, 48)
    huge.k = [1e12, 0, 32, 0, 1e12, 24, 0, 0, 1]
    with pytest.raises(InvalidCameraInfoError, match="100 x the 64x48"):
        camera_info_to_intrinsics(huge)
    odd = intrinsics_to_camera_info(K, 64, 48, distortion_model="fisheye_x", D=(0.1, 0.2, 0.3))
    assert camera_info_to_intrinsics(odd).distortion_model == "fisheye_x"  # unknown: K of the image still holds


def test_the_node_checks_refuse_each_message_before_it_is_queued():
    proc = _checks(max_depth_m=4.0)
    depth = np.full((48, 64), 0.8, np.float32)
    rgb = numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8")
    proc.check_message("rgb", rgb)
    proc.check_message("depth", numpy_to_image(depth, "32FC1"))
    for value in (np.nan, np.inf, 0.0, -1.0, 1e9, 5.0):
        with pytest.raises(InputProblem, match="max_depth_m=4") as e:
            proc.check_message("depth", numpy_to_image(np.full_like(depth, value), "32FC1"))
        assert e.value.cause == "no_valid_depth"
    sparse = np.zeros_like(depth)
    sparse.flat[::20] = 0.8  # 5% valid: more than min_points, fewer than min_valid_depth_fraction 0.1
    with pytest.raises(InputProblem, match=r"min_valid_depth_fraction=0\.1"):
        proc.check_message("depth", numpy_to_image(sparse, "32FC1"))
    _checks(min_valid_depth_fraction=0.0).check_message("depth", numpy_to_image(sparse, "32FC1"))
    with pytest.raises(UnsupportedEncodingError):
        proc.check_message("depth", numpy_to_image(np.zeros((48, 64), np.uint8), "mono8"))
    with pytest.raises(InputProblem, match="max_image_pixels") as e:
        _checks(max_image_pixels=100).check_message("rgb", rgb)
    assert e.value.cause == "image_too_large"


def test_the_node_checks_a_set_against_its_camera_info_before_the_mailbox():
    proc = _checks()
    rgb = numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8")
    depth = numpy_to_image(np.full((48, 64), 0.8, np.float32), "32FC1")
    info = intrinsics_to_camera_info(K, 64, 48)
    proc.check_set(rgb, depth, info)
    with pytest.raises(InputProblem) as e:
        proc.check_set(rgb, depth, None)
    assert e.value.cause == "no_camera_info"
    with pytest.raises(InvalidCameraInfoError, match=r"64x48 image.*but the image is 32x24"):
        small = numpy_to_image(np.zeros((24, 32, 3), np.uint8), "rgb8")
        proc.check_set(small, numpy_to_image(np.full((24, 32), 0.8, np.float32), "32FC1"), info)
    with pytest.raises(ImageSizeMismatchError):
        proc.check_set(rgb, numpy_to_image(np.full((24, 32), 0.8, np.float32), "32FC1"), info)
    with pytest.raises(InputProblem) as e:
        proc.check_set(rgb, depth, info, numpy_to_image(np.zeros((24, 32), np.uint8), "mono8"))
    assert e.value.cause == "bad_mask"
    bad = CameraInfo(width=64, height=48)
    bad.k = [1e12, 0, 32, 0, 1e12, 24, 0, 0, 1]
    with pytest.raises(InvalidCameraInfoError):
        proc.check_camera_info(bad)


def test_every_malformed_mutation_is_refused_by_the_node_checks():
    """What the generator calls malformed is what the callbacks and the set check refuse (and its valid variants
    pass them), so the cross-process figures below measure refusals, not frames the node had to process."""
    from rgbd_pose.bad_input import CONTENT_FAULTS, INFO_FAULTS, MALFORMED, MUTATIONS, VALID_VARIANTS, mutated

    proc = _checks()
    rng = np.random.default_rng(3)
    rgb = numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8")
    # a scene's depth, 0.3 .. 3 m with every mantissa bit in use: its bytes read as another layout look random
    depth = numpy_to_image((0.3 + 2.7 * rng.random((48, 64))).astype(np.float32), "32FC1")
    info = intrinsics_to_camera_info(K, 64, 48)
    assert set(MALFORMED) | set(VALID_VARIANTS) | set(INFO_FAULTS) | set(CONTENT_FAULTS) == set(MUTATIONS)

    def refused(s) -> bool:
        if any(s.stamp_offsets_ns):
            return True  # the synchroniser's outlier rule: test_node_parts.py
        try:
            proc.check_message("rgb", s.rgb)
            proc.check_message("depth", s.depth)
            proc.check_camera_info(s.info)
            proc.check_set(s.rgb, s.depth, s.info)
        except (InputProblem, ValueError):
            return True
        return False

    for kind in MALFORMED:
        for _ in range(12):
            s = mutated(rgb, depth, info, rng, [kind])
            assert refused(s), (kind, s.mutations)
    for _ in range(60):
        s = mutated(rgb, depth, info, rng)
        assert refused(s), s.mutations
    for kind in VALID_VARIANTS:
        s = mutated(rgb, depth, info, rng, [kind])
        assert not refused(s), kind
    for kind in INFO_FAULTS:  # the CameraInfo is refused; its images pass (with the last good CameraInfo)
        s = mutated(rgb, depth, info, rng, [kind])
        with pytest.raises(InvalidCameraInfoError):
            proc.check_camera_info(s.info)
            proc.check_set(s.rgb, s.depth, s.info)  # a CameraInfo of another size: the set's check refuses it
        proc.check_set(s.rgb, s.depth, info)


@pytest.mark.slow
def test_malformed_sets_at_camera_rate_cost_no_good_frame():
    """A pose_node process, 20 Hz: control and every-other-malformed alternated twice, then 39 of 40. (The valid
    variants, which the node must answer, pass the checks above; the benchmark streams them too.)"""
    from rgbd_pose.bad_input import merged, run_bad_input, standard_phases

    # max_age_ms off: on a loaded machine a good set may wait behind a re-detection for longer than its default
    # (1 s), and that would measure the machine, not what malformed sets cost
    phases = standard_phases(control=80, every_other=160, one_in_40=400, blocks=2)
    run = run_bad_input(phases, params={"max_age_ms": 0.0})
    r = merged(run)
    control, every_other, most = r["control"], r["every_other"], r["39_of_40"]
    summary = {k: v.as_dict() for k, v in r.items()}
    assert control.good_sent == 80 and every_other.good_sent == 80 and most.good_sent == 10, summary
    assert control.good_answered >= 3, summary  # the node ran: a comparison with nothing would say nothing
    assert every_other.fraction >= 0.9 * control.fraction, summary
    assert most.fraction >= 0.9, summary
    assert sum(p.refused_answered for p in r.values()) == 0, summary  # a malformed set never publishes
    assert every_other.bad_answered == 0 and most.bad_answered == 0, summary
    assert run.tracebacks == 0 and run.numpy_warnings == 0, run.log[-4000:]
    assert "frame rejected (" in run.log  # refusals are named in the log, by cause
    assert len(run.rss_mb) >= 10 and max(run.rss_mb) - run.rss_mb[1] < 300, run.rss_mb
