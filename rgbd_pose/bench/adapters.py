"""``adapters``: msg_adapters' decode and encode."""

from __future__ import annotations

from .fixtures import synthetic_rgbd_messages
from .timing import timeit


def bench_adapters(repeats: int = 200) -> dict[str, dict[str, float]]:
    """msg_adapters on a 640x480 rgb8 + 16UC1 pair (target: pair decode <= 1 ms)."""
    from msg_adapters import (
        camera_info_to_intrinsics,
        decode_rgbd_frame,
        depth_to_metres,
        image_to_numpy,
        numpy_to_image,
        rgbd_to_numpy,
    )

    rgb_msg, depth_msg, info = synthetic_rgbd_messages()
    rgb = image_to_numpy(rgb_msg)
    return {
        "decode_rgb8_depth16_pair": timeit(lambda: rgbd_to_numpy(rgb_msg, depth_msg), repeats),
        "decode_frame_with_camera_info": timeit(lambda: decode_rgbd_frame(rgb_msg, depth_msg, info), repeats),
        "decode_rgb8": timeit(lambda: image_to_numpy(rgb_msg), repeats),
        "depth16_to_metres": timeit(lambda: depth_to_metres(depth_msg), repeats),
        "camera_info_to_intrinsics": timeit(lambda: camera_info_to_intrinsics(info, image_shape=(480, 640)), repeats),
        "encode_rgb8": timeit(lambda: numpy_to_image(rgb, "rgb8", rgb_msg.header), repeats),
    }
