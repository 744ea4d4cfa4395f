"""model.inference.rotations and model.inference.anchors, against scipy and known facts of the rotation groups."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from model import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_multiply,
    quaternion_to_matrix,
    rotation_anchors,
    standardize_quaternion,
)

torch.manual_seed(0)
RZ90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def same_rotation(q1, q2, atol=1e-9):
    """Quaternions compared by |dot| = 1, so q and -q count as equal."""
    return torch.allclose((q1 * q2).sum(-1).abs(), torch.ones(q1.shape[:-1], dtype=q1.dtype), atol=atol)


def random_quats(n, seed=0):
    return torch.from_numpy(np.roll(Rotation.random(n, random_state=seed).as_quat(), 1, axis=-1))  # wxyz


def test_quat_to_matrix_matches_scipy():
    """quat -> mtx agrees with scipy (which is scalar-last)."""
    q = random_quats(200)
    expected = torch.from_numpy(Rotation.from_quat(np.roll(q.numpy(), -1, axis=-1)).as_matrix())
    torch.testing.assert_close(quaternion_to_matrix(q), expected, atol=1e-12, rtol=0)


def test_matrix_quat_round_trip():
    """mtx -> quat -> mtx, float64, w >= 0."""
    R = quaternion_to_matrix(random_quats(500, seed=1))
    q = matrix_to_quaternion(R)
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(quaternion_to_matrix(q), R, atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-8, 1e-10])
def test_matrix_to_quaternion_near_0_and_180(angle):
    axes = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    R = torch.from_numpy(Rotation.from_rotvec((axes * angle).numpy()).as_matrix())
    q = matrix_to_quaternion(R)
    torch.testing.assert_close(quaternion_to_matrix(q), R, atol=1e-12, rtol=0)


def test_90_degrees_about_z():
    q = matrix_to_quaternion(RZ90)
    s = math.sqrt(0.5)
    torch.testing.assert_close(q, torch.tensor([s, 0.0, 0.0, s], dtype=torch.float64))
    torch.testing.assert_close(
        quaternion_to_matrix(q) @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
        torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64),
        atol=1e-15,
        rtol=0,
    )


def test_product_is_composition():
    """R(a * b) = R(a) R(b): apply b first."""
    a, b = random_quats(100, 2), random_quats(100, 3)
    torch.testing.assert_close(
        quaternion_to_matrix(quaternion_multiply(a, b)),
        quaternion_to_matrix(a) @ quaternion_to_matrix(b),
        atol=1e-12,
        rtol=0,
    )


def test_geodesic_angle_matches_scipy_everywhere():
    a, b = random_quats(300, 4), random_quats(300, 5)
    Ra, Rb = quaternion_to_matrix(a), quaternion_to_matrix(b)
    expected = torch.from_numpy((Rotation.from_matrix(Ra.numpy()).inv() * Rotation.from_matrix(Rb.numpy())).magnitude())
    torch.testing.assert_close(geodesic_angle(Ra, Rb), expected, atol=1e-10, rtol=0)
    torch.testing.assert_close(quaternion_angle(a, b), expected, atol=1e-10, rtol=0)
    tiny = torch.from_numpy(Rotation.from_rotvec([1e-9, 0, 0]).as_matrix())
    assert abs(geodesic_angle(torch.eye(3, dtype=torch.float64), tiny).item() - 1e-9) < 1e-15
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert abs(geodesic_angle(torch.eye(3, dtype=torch.float64), flip).item() - math.pi) < 1e-12


def test_gradients_are_finite():
    q = random_quats(20, 6).requires_grad_()
    R = quaternion_to_matrix(q)
    loss = geodesic_angle(R, torch.eye(3, dtype=torch.float64).expand(20, 3, 3)).sum()
    loss = loss + matrix_to_quaternion(R.detach().requires_grad_()).sum()
    loss.backward()
    assert torch.isfinite(q.grad).all()


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"Invalid quaternion shape \(3, 3\)"):
        quaternion_to_matrix(torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"Invalid rotation matrix shape \(4, 4\)"):
        matrix_to_quaternion(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="n in"):
        rotation_anchors(30)


# ---- anchors ----

ANGLE_COUNTS = {  # rotation angle [deg] -> number of group elements
    12: {0: 1, 120: 8, 180: 3},
    24: {0: 1, 90: 6, 120: 8, 180: 9},
    60: {0: 1, 72: 12, 120: 20, 144: 12, 180: 15},
}
SPACING = {12: 120.0, 24: 90.0, 60: 72.0}


def anchors64(n):
    return rotation_anchors(n, dtype=torch.float64)


@pytest.mark.parametrize("n", [12, 24, 60])
def test_anchor_format(n):
    a = rotation_anchors(n)
    assert a.shape == (n, 4) and a.dtype == torch.float32
    assert (a[:, 0] >= 0).all()
    torch.testing.assert_close(a.norm(dim=-1), torch.ones(n))
    torch.testing.assert_close(a[0], torch.tensor([1.0, 0, 0, 0]))
    from model.inference import anchors as anchors_module

    anchors_module._anchors_np.cache_clear()  # rebuild from scratch: the order must not depend on a cache
    assert torch.equal(a, rotation_anchors(n)), "order must be deterministic"
    angles = 2 * torch.atan2(a[:, 1:].norm(dim=-1), a[:, 0])
    assert (angles[1:] >= angles[:-1] - 1e-6).all(), "ordered by rotation angle"
    assert torch.equal(standardize_quaternion(a), a)


@pytest.mark.parametrize("n", [12, 24, 60])
def test_group_closure(n):
    """The product of any two elements is an element (and the elements are distinct)."""
    a = anchors64(n)
    prods = quaternion_multiply(a[:, None], a[None, :]).reshape(-1, 4)
    dots = (prods @ a.T).abs()  # |<q, anchor>| = 1 iff same rotation
    assert torch.allclose(dots.max(1).values, torch.ones(n * n, dtype=torch.float64), atol=1e-9)
    assert (dots.max(1).values > 1 - 1e-9).sum() == n * n
    self_dots = (a @ a.T).abs() - torch.eye(n, dtype=torch.float64)
    assert self_dots.max() < 1 - 1e-6, "duplicate anchors"


@pytest.mark.parametrize("n", [12, 24, 60])
def test_rotation_angle_counts(n):
    angles = torch.rad2deg(2 * torch.atan2(anchors64(n)[:, 1:].norm(dim=-1), anchors64(n)[:, 0].abs()))
    values, counts = torch.unique(angles.round(), return_counts=True)
    assert dict(zip(values.int().tolist(), counts.tolist(), strict=True)) == ANGLE_COUNTS[n]


@pytest.mark.parametrize("n", [12, 24, 60])
def test_nearest_anchor_spacing(n):
    a = anchors64(n)
    d = torch.rad2deg(quaternion_angle(a[:, None], a[None, :]))
    d.fill_diagonal_(float("inf"))
    torch.testing.assert_close(d.min(1).values, torch.full((n,), SPACING[n], dtype=torch.float64))


def test_icosahedral_five_fold_axes_are_icosahedron_vertices():
    """The 12 rotations by 72 deg turn about the 6 vertex axes of the icosahedron with vertices
    at the cyclic permutations of (0, +-phi, +-1), the orientation the method's generators fix."""
    phi = (1 + math.sqrt(5)) / 2
    base = [(0.0, s1 * phi, s2 * 1.0) for s1 in (1, -1) for s2 in (1, -1)]
    vertices = torch.tensor([v[i:] + v[:i] for v in base for i in range(3)], dtype=torch.float64)
    vertices = torch.nn.functional.normalize(vertices, dim=-1)
    a = anchors64(60)
    angles = torch.rad2deg(2 * torch.atan2(a[:, 1:].norm(dim=-1), a[:, 0]))
    axes = torch.nn.functional.normalize(a[(angles - 72).abs() < 1e-6, 1:], dim=-1)
    assert axes.shape == (12, 3)
    assert ((axes @ vertices.T).abs().max(1).values > 1 - 1e-9).all()


def test_covering_radius_of_60():
    """No rotation is farther than ~44.3-44.5 deg from its nearest icosahedral anchor.

    Sampling bounds the radius from below; local maximisation from the worst samples
    finds the Voronoi vertex, measured here at 44.48 deg.
    """
    a = anchors64(60)
    g = torch.Generator().manual_seed(0)
    samples = torch.nn.functional.normalize(torch.randn(20000, 4, dtype=torch.float64, generator=g), dim=-1)
    nearest = quaternion_angle(samples[:, None], a[None]).min(1).values
    worst = samples[nearest.argsort(descending=True)[:5]]

    def neg_nearest(x):
        q = torch.from_numpy(x / np.linalg.norm(x))
        return -quaternion_angle(q[None], a).min().item()

    refined = max(
        -minimize(
            neg_nearest, w.numpy(), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 3000}
        ).fun
        for w in worst
    )
    assert 44.2 <= math.degrees(refined) <= 44.6


def test_rotvec_to_matrix_matches_scipy_including_zero_and_half_turns():
    from model.inference.rotations import rotvec_to_matrix

    g = torch.Generator().manual_seed(3)
    w = torch.randn(50, 3, generator=g, dtype=torch.float64)
    w = torch.cat([w, torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0.0, math.pi, 0.0]], dtype=torch.float64)])
    torch.testing.assert_close(
        rotvec_to_matrix(w), torch.from_numpy(Rotation.from_rotvec(w.numpy()).as_matrix()), atol=1e-12, rtol=0
    )


# ---- the two implementations: numpy at the ROS boundary (msg_adapters), torch inside (model) ----
def _hard_rotations(n: int = 400, seed: int = 3) -> np.ndarray:
    """Random rotations plus the cases where the two conversions branch: near identity, half turns about
    each axis and about diagonals (trace near -1), and angles just under pi."""
    R = list(Rotation.random(n, random_state=seed).as_matrix())
    axes = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, -2, 0.5]]
    for ax in axes:
        ax = np.asarray(ax, float) / np.linalg.norm(ax)
        for angle in (0.0, 1e-7, math.pi - 1e-6, math.pi, 2.0):
            R.append(Rotation.from_rotvec(ax * angle).as_matrix())
    return np.stack(R)


def test_the_numpy_and_torch_rotation_conversions_agree():
    from msg_adapters import rotation as np_rot

    R = _hard_rotations()
    q_np = np_rot.matrix_to_quaternion(R)
    q_t = matrix_to_quaternion(torch.from_numpy(R)).numpy()
    assert (q_np[:, 0] >= 0).all() and (q_t[:, 0] >= -1e-12).all()  # both standardised, w >= 0
    dots = np.abs((q_np * q_t).sum(-1))
    assert np.allclose(dots, 1.0, atol=1e-9)  # the same rotation; the sign may differ only at w = 0
    np.testing.assert_allclose(q_np[q_np[:, 0] > 1e-6], q_t[q_np[:, 0] > 1e-6], atol=1e-9)  # else the same numbers
    np.testing.assert_allclose(np_rot.quaternion_to_matrix(q_np), R, atol=1e-9)
    np.testing.assert_allclose(quaternion_to_matrix(torch.from_numpy(q_np)).numpy(), R, atol=1e-9)
    np.testing.assert_allclose(
        np_rot.standardize_quaternion(-q_np), standardize_quaternion(torch.from_numpy(-q_np)), atol=0
    )


def test_matrix_to_rotvec_matches_scipy_including_zero_and_near_half_turns():
    from model.inference.rotations import matrix_to_rotvec

    w = torch.tensor(Rotation.random(200, random_state=4).as_rotvec(), dtype=torch.float64)
    w = torch.cat([w, torch.zeros(1, 3), torch.tensor([[0.0, 0.0, math.pi - 1e-6]])])
    R = torch.from_numpy(Rotation.from_rotvec(w.numpy()).as_matrix())
    torch.testing.assert_close(matrix_to_rotvec(R), w, atol=1e-9, rtol=0)
    # a batch without a near half turn takes the skew part and the trace: the same vectors, tiny angles included
    small = w.norm(dim=-1) < 2.6
    tiny = torch.tensor([[1e-9, -2e-9, 0.5e-9], [1e-5, 0.0, 0.0]], dtype=torch.float64)
    R_small = torch.cat([R[small], torch.from_numpy(Rotation.from_rotvec(tiny.numpy()).as_matrix())])
    torch.testing.assert_close(matrix_to_rotvec(R_small), torch.cat([w[small], tiny]), atol=1e-9, rtol=0)
