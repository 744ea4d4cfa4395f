"""Small synthetic pose samples for network tests: an asymmetric object at known poses; a ray caster for
the renderer's depth."""

import math

import numpy as np
import torch


def asymmetric_model(M=500, seed=0):
    """Points of an anisotropic blob with an off-axis bump: no rotational symmetry [m]."""
    g = torch.Generator().manual_seed(seed)
    body = torch.randn(M, 3, generator=g) * torch.tensor([0.05, 0.03, 0.015])
    bump = torch.randn(M // 5, 3, generator=g) * 0.008 + torch.tensor([0.04, 0.025, 0.0])
    return torch.cat([body, bump])[:M]


def random_rotations(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    from model import quaternion_to_matrix

    return quaternion_to_matrix(torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1))


def render_crop(model, R, t, crop, focal=300.0):
    """Splat the posed model into a crop centred on t's projection; colour encodes model xyz (a texture).

    Returns the crop (3 x S x S, roughly ImageNet-normalised) and each model point's flat pixel index.
    """
    cam = model @ R.T + t
    u = focal * cam[:, 0] / cam[:, 2] - focal * t[0] / t[2] + crop / 2
    v = focal * cam[:, 1] / cam[:, 2] - focal * t[1] / t[2] + crop / 2
    ui = u.round().long().clamp(0, crop - 1)
    vi = v.round().long().clamp(0, crop - 1)
    colour = (model - model.min(0).values) / (model.max(0).values - model.min(0).values)  # [0, 1] per axis
    img = torch.full((3, crop, crop), 0.5)
    order = torch.argsort(cam[:, 2], descending=True)  # far first, near points overwrite
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            img[:, (vi[order] + dv).clamp(0, crop - 1), (ui[order] + du).clamp(0, crop - 1)] = colour[order].T
    return (img - 0.45) / 0.25, vi * crop + ui


def samples(n=4, n_points=256, crop=64, n_objects=1, seed=0):
    """A batch: rgb, points, choose, obj_idx, R_gt, t_gt, model points (B x M x 3), diameters."""
    g = torch.Generator().manual_seed(seed + 1)
    model = asymmetric_model(seed=seed)
    R = random_rotations(n, seed)
    t = torch.tensor([0.0, 0.0, 0.6]) + (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([0.2, 0.2, 0.2])
    idx = torch.stack([torch.randperm(model.shape[0], generator=g)[:n_points] for _ in range(n)])
    pts = model[idx] @ R.transpose(1, 2) + t[:, None]
    pts = pts + 0.001 * torch.randn(pts.shape, generator=g)
    crops = [render_crop(model, R[i], t[i], crop) for i in range(n)]
    rgb = torch.stack([c[0] for c in crops])
    choose = torch.stack([crops[i][1][idx[i]] for i in range(n)])
    diam = torch.cdist(model, model).max().expand(n).clone()
    obj = torch.arange(n) % n_objects
    return dict(
        rgb=rgb,
        points=pts,
        choose=choose,
        obj_idx=obj,
        R_gt=R,
        t_gt=t,
        model_points=model.expand(n, -1, -1).contiguous(),
        diameters=diam,
    )


def rotation_error_deg(R_pred, R_gt):
    from model import geodesic_angle

    return geodesic_angle(R_pred, R_gt) * 180.0 / math.pi


def detection(**overrides):
    """A pipeline Detection of object 1 at 0.5 m straight ahead, identity rotation, plausible scores."""
    from model.inference.results import Detection

    d = dict(
        obj_id=1,
        class_idx=0,
        R_m2c=np.eye(3),
        t_m2c=np.array([0.0, 0.0, 0.5]),
        sigma=0.1,
        sigma_all=np.zeros(60),
        anchor=0,
        inlier_ratio=0.9,
        inlier_count=450,
        valid_points=500,
        degenerate=False,
        box=(0, 0, 320, 240),
        seg_score=0.9,
        fit_residual_m=0.003,
    )
    return Detection(**{**d, **overrides})


def ray_mesh_depth(rays: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Möller-Trumbore from the camera centre: the nearest hit's optical depth per ray (rays with z = 1;
    tris T x 3 x 3 in the camera frame), inf where a ray hits nothing."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    out = np.full(len(rays), np.inf)
    for i, ray in enumerate(rays):
        pvec = np.cross(ray, e2)
        det = (e1 * pvec).sum(1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = (-v0 * pvec).sum(1) * inv
        q = np.cross(-v0, e1)
        v = (ray * q).sum(1) * inv
        t = (e2 * q).sum(1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if hit.any():
            out[i] = t[hit].min()
    return out
