"""Rotations of symmetric objects and rotation angles, in numpy: the one place for both.

A symmetric object's equivalent poses are R S for its discrete symmetries S (model frame) and R Rot(axis,
phi) about a continuous axis. ``nearest_equivalent`` picks the one nearest a reference (tracking keeps a
track's choice, the alternatives and the metrics compare rotations up to symmetry); ``canonical`` the
one nearest the camera's axes (a new track's); ``rotation_angle_deg`` is the angle between two rotations.
"""

from __future__ import annotations

import math

import numpy as np


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle [deg] of the rotation between Ra and Rb (atan2 of its sine and cosine: accurate near 0 and
    180 degrees, where the arccos of a clamped cosine loses half the digits)."""
    rel = np.asarray(Ra, dtype=np.float64).T @ np.asarray(Rb, dtype=np.float64)
    cos = (np.trace(rel) - 1.0) / 2.0
    sin = np.linalg.norm([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]]) / 2.0
    return math.degrees(math.atan2(sin, cos))


def turned_nearest(R: np.ndarray, R_ref: np.ndarray, axis) -> np.ndarray:
    """R turned about its model-frame ``axis``, R Rot(axis, phi), by the angle that brings it nearest R_ref:
    phi maximises trace(R_ref^T R Rot(axis, phi)), in closed form."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    M = R_ref.T @ R
    phi = math.atan2(float(np.trace(M @ K)), float(np.trace(M) - a @ M @ a))
    return R @ (np.eye(3) + math.sin(phi) * K + (1 - math.cos(phi)) * K @ K)


def _rotation(S) -> np.ndarray:
    """A symmetry's rotation: from a 3 x 3, a 4 x 4 or 16 row-major numbers."""
    S = np.asarray(S, dtype=np.float64)
    return S if S.shape == (3, 3) else S.reshape(4, 4)[:3, :3]


def equivalents(R: np.ndarray, discrete) -> list[np.ndarray]:
    """R and its discrete symmetric equivalents R S (``discrete``: model-frame 3 x 3, 4 x 4 or 16 numbers)."""
    R = np.asarray(R, dtype=np.float64)
    return [R] + [R @ _rotation(S) for S in discrete]


def nearest_equivalent(R: np.ndarray, R_ref: np.ndarray, discrete=(), axis=None) -> np.ndarray:
    """Of the poses equivalent to R under the object's symmetries, the one nearest (in angle) to ``R_ref``.

    About a continuous ``axis`` (model frame) the best turn is found in closed form. Symmetries given with a
    translation (BOP's offsets) keep their rotation only: the model frame here is the box centre, where
    the offsets of the declared symmetries are zero."""
    best, best_tr = R, -np.inf
    for E in equivalents(R, discrete):
        if axis is not None:
            E = turned_nearest(E, R_ref, axis)
        tr = float(np.trace(R_ref.T @ E))
        if tr > best_tr + 1e-12:
            best, best_tr = E, tr
    return best


def canonical(R: np.ndarray, discrete=(), axis=None) -> np.ndarray:
    """The equivalent of R whose model axes are nearest the camera's (nearest the identity): the choice of a
    new track, so that the same view of a symmetric object always gets the same pose."""
    return nearest_equivalent(R, np.eye(3), discrete, axis)


def equivalent_angle(Ra: np.ndarray, Rb: np.ndarray, discrete=(), axis=None) -> float:
    """The angle [deg] between two rotations of an object, the nearest of its symmetries taken (about a
    continuous axis: the angle between the posed axes)."""
    return rotation_angle_deg(Ra, nearest_equivalent(Rb, Ra, discrete, axis))
