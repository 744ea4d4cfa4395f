"""The synthetic camera: intrinsics, the OpenGL matrices TinyRenderer takes, a camera's path through a
sequence, the rasterised silhouette, and the depth sensors' noise models (gaussian, structured light,
time of flight, holes).

TinyRenderer is one pixel row off an ideal pinhole camera (measured: docs/data.md), so the OpenGL
projection is built with cy + 1; the depth error against ray-plane intersection is then ~0.003 mm
instead of ~1 mm."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .synth_config import SynthConfig, kind_of


def scene_camera_K(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """The scene's intrinsics: cfg's, or drawn from its ``focal`` / ``principal_offset`` ranges."""
    K = cfg.K
    if cfg.focal is not None:
        K[0, 0] = K[1, 1] = rng.uniform(*cfg.focal)
    if cfg.principal_offset > 0:
        K[:2, 2] += rng.uniform(-cfg.principal_offset, cfg.principal_offset, 2)
    return K


def projection_matrix(cfg: SynthConfig, K: np.ndarray | None = None) -> list[float]:
    """OpenGL projection of the pinhole K (default cfg.K), with TinyRenderer's one-row offset (cy + 1)."""
    K = cfg.K if K is None else K
    W, H, n, f = cfg.width, cfg.height, cfg.near, cfg.far
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2] + 1.0
    P = np.array(
        [
            [2 * fx / W, 0.0, 1 - 2 * cx / W, 0.0],
            [0.0, 2 * fy / H, 2 * cy / H - 1, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return P.T.reshape(-1).tolist()  # column-major


def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R_w2c, t_w2c) of an optical-frame camera (x right, y down, z forward), world z up."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R_w2c = np.stack([right, down, fwd], 0)
    return R_w2c, -R_w2c @ eye


def view_matrix(R_w2c: np.ndarray, t_w2c: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_w2c, t_w2c
    return (np.diag([1.0, -1.0, -1.0, 1.0]) @ T).T.reshape(-1).tolist()  # OpenGL camera looks down -z


def depth_from_buffer(buf: np.ndarray, cfg: SynthConfig) -> np.ndarray:
    n, f = cfg.near, cfg.far
    return (f * n / (f - (f - n) * buf)).astype(np.float32)


def rasterise_mask(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Silhouette of a posed mesh: union of its projected triangles (all in front of the camera)."""
    z = vertices_cam[:, 2]
    uv = np.stack([K[0, 0] * vertices_cam[:, 0] / z + K[0, 2], K[1, 1] * vertices_cam[:, 1] / z + K[1, 2]], 1)
    front = (z[faces] > 1e-3).all(1)
    tris = np.round(uv[faces[front]] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    mask = np.zeros((height, width), np.uint8)
    for tri in tris:  # one call per triangle: fillPoly on many overlapping ones would apply even-odd
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def camera_on_path(cfg: SynthConfig, path: list, im_id: int, rng: np.random.Generator):
    """(azimuth, elevation [rad], distance [m], target (3,)) of image ``im_id`` of a sequence that starts at
    ``path`` = [az, el, dist, target, eye drift, target drift] (the drifts: handheld's random walk, updated in
    place). ``trajectory`` none: the start itself."""
    az, el, dist, target = path[0], path[1], path[2], path[3]
    t = im_id / cfg.frame_rate
    if cfg.trajectory == "orbit":
        az = az + math.radians(cfg.orbit_deg_s) * t
    elif cfg.trajectory == "approach":
        dist = max(0.3, dist - cfg.approach_m_s * t)
    elif cfg.trajectory == "handheld" and im_id > 0:
        path[4] += rng.normal(0, cfg.handheld_mm / 1000, 3)
        path[5] += rng.normal(0, cfg.handheld_mm / 1000, 3)
    return az, el, dist, target + path[5]


def noisy_depth(
    depth: np.ndarray, cfg: SynthConfig, rng: np.random.Generator, rng2: np.random.Generator, rgb: np.ndarray, fx: float
) -> np.ndarray:
    """The sensor's depth: ``rng`` draws what the original generator drew (gaussian, holes), ``rng2`` the rest."""
    out = depth.copy()
    model = kind_of("depth_model", cfg.depth_model, rng2)
    k = cfg.depth_noise_scale
    if model == "gaussian":
        sigma = 0.004 * k * out**2  # ~1 mm at 0.5 m, ~4 mm at 1 m (structured-light-like)
        out += rng.normal(size=out.shape).astype(np.float32) * sigma.astype(np.float32)
    elif model == "structured_light":
        out = _structured_light(out, rng2, fx, k)
    elif model == "tof":
        out = _time_of_flight(out, rng2, rgb, k)
    if cfg.depth_holes > 0:
        out[rng.random(out.shape) < cfg.depth_holes] = 0.0
        edges = cv2.Canny((np.clip(depth, 0, 2.55) * 100).astype(np.uint8), 5, 15) > 0
        out[edges & (rng.random(out.shape) < 0.5)] = 0.0
    return out


def _structured_light(
    depth: np.ndarray, rng: np.random.Generator, fx: float, k: float, baseline: float = 0.05
) -> np.ndarray:
    """A stereo / projector sensor: disparity noise and 1/8 px quantisation, the projector's shadow missing.

    Depth z <-> disparity d = fx * b / z. Noise of 0.08 px (x k) on d gives ~1 mm at 0.5 m with
    fx 600 and grows with z^2; a pixel is missing where a surface in front of it, up to the
    disparity change to the right, hides it from a projector ``baseline`` to the right: a band left of
    each near object's left edge, as wide as the disparity jump.
    """
    valid = depth > 0
    d0 = np.where(valid, fx * baseline / np.maximum(depth, 1e-6), 0.0)
    disp = np.round((d0 + rng.normal(0.0, 0.08 * k, depth.shape) * valid) * 8) / 8
    out = np.where(valid & (disp > 0), fx * baseline / np.maximum(disp, 1e-6), 0.0).astype(np.float32)
    # projector shadow: pixel x is occluded when some pixel x + j is nearer by enough that its
    # disparity exceeds this pixel's by j
    shadow = np.zeros(depth.shape, bool)
    jump = d0.max(initial=0) - d0[valid].min(initial=0) if valid.any() else 0.0
    for j in range(1, int(min(64, math.ceil(jump))) + 1):  # the widest a shadow can be
        nb = np.zeros_like(d0)
        nb[:, :-j] = d0[:, j:]
        shadow |= nb - d0 > j
    out[shadow] = 0.0
    out[rng.random(depth.shape) < 0.003 * k] = 0.0  # speckle dropouts
    return out


def _time_of_flight(depth: np.ndarray, rng: np.random.Generator, rgb: np.ndarray, k: float) -> np.ndarray:
    """A ToF sensor: noise growing with depth and falling with the surface's brightness, mixed edge pixels."""
    valid = depth > 0
    bright = rgb.mean(-1) / 255.0
    sigma = k * (0.001 + 0.002 * depth) / np.sqrt(np.clip(bright, 0.05, 1.0))
    out = depth + rng.normal(size=depth.shape) * sigma
    # flying pixels: at a depth edge a pixel sees both surfaces and reports a depth between them
    edges = cv2.Canny((np.clip(depth, 0, 2.55) * 100).astype(np.uint8), 5, 15) > 0
    edges = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near = cv2.erode(np.where(valid, depth, 100.0).astype(np.float32), np.ones((5, 5), np.uint8))
    far = cv2.dilate(depth.astype(np.float32), np.ones((5, 5), np.uint8))
    w = rng.random(depth.shape)
    mixed = edges & (rng.random(depth.shape) < 0.5)
    out[mixed] = (w * near + (1 - w) * far)[mixed]
    out[bright < 0.04] = 0.0  # too little light comes back from black surfaces
    return np.where(valid, out, 0.0).astype(np.float32)
