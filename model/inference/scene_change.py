"""Whether the scene changed since the last detection: the gate of a re-detection while the camera is still.

A re-detection in mode track finds what came into view and corrects the tracks; on a still camera over a
still table it finds again what it found last time, and on 2 CPU cores it costs what 5-20 tracked frames
cost (the segmentation alone 120-190 ms; 450-550 ms more when it poses the instances that no track
explains, as on a table of 12 instances). ``Reference`` keeps, from the first tracked frame after a
detection, the held tracks' poses and a sparse copy of the depth; ``Reference.changed`` says what changed
since, or None:

- **the tracks**: a held track farther than ``max_shift`` or turned more than ``max_turn_deg`` (up to its
  object's symmetries) from every reference track of its object, or another number of tracks (a camera
  that moves moves every track; a pushed object moves its own);
- **the depth outside the tracks**: on every ``stride``-th row and column, the samples valid in both
  frames and outside every held track's projected box (grown by ``box_margin_px``) whose depth moved by
  more than ``depth_tol`` + ``depth_tol_per_m`` x depth; after a 3 x 3 erosion (which removes the
  flicker of single samples at depth edges and the sensor's speckle) at least ``min_changed`` of them
  (an object put down or taken away, a person's hand).

The caller (sequence.FrameSequence) re-detects anyway every ``redetect_still_period_s``. No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_erosion

from .symmetry import equivalent_angle


@dataclass(frozen=True)
class ChangeConfig:
    stride: int = 4  # depth samples on every stride-th row and column
    depth_tol: float = 0.02  # [m] a sample changed when its depth moved by more than this ...
    depth_tol_per_m: float = 0.01  # ... plus this much per metre of depth (the sensor's noise grows with it)
    box_margin_px: int = 8  # the held tracks' projected boxes, grown by this, are left out of the depth test
    min_changed: int = 2  # changed samples left after the erosion
    # a track whose centre moved more since the reference, or that turned more: changed. Not less: in the first
    # seconds after a detection a held track settles by up to 4 mm and 8 degrees on a still table, and a camera
    # that moves moves every track by more (at 0.7 m, a turn of 1 degree moves a centre by 12 mm)
    max_shift: float = 0.01  # [m]
    max_turn_deg: float = 15.0


@dataclass
class Reference:
    """The held tracks (class index, R, t) and the sparse depth [m] of one frame."""

    tracks: list[tuple[int, np.ndarray, np.ndarray]]
    depth: np.ndarray  # every stride-th row and column, float32, 0 where invalid
    cfg: ChangeConfig

    @classmethod
    def capture(cls, depth_m, tracks: list, cfg: ChangeConfig = ChangeConfig()) -> Reference:
        """``tracks``: the held Detections (class_idx, R_m2c, t_m2c)."""
        return cls(_tracks(tracks), _sparse(depth_m, cfg.stride), cfg)

    def changed(self, depth_m, tracks: list, boxes: list[tuple], symmetry_of=None) -> str | None:
        """What changed since the reference (module docstring), or None: ``tracks`` the Detections held on
        this frame, ``boxes`` their projected image boxes (x0, y0, x1, y1) [px], ``symmetry_of``: a class
        index's (discrete rotations, continuous axis), so that a turn to an equivalent pose (a cylinder's about
        its axis, which no depth shows) is no change."""
        no_symmetry = ([], None)
        cfg = self.cfg
        now = _tracks(tracks)
        if len(now) != len(self.tracks):
            return f"{len(now)} tracks held, {len(self.tracks)} at the last detection"
        for c, R, t in now:
            sym = symmetry_of(c) if symmetry_of is not None else no_symmetry
            same = [
                (float(np.linalg.norm(t - t0)), equivalent_angle(R0, R, *sym)) for c0, R0, t0 in self.tracks if c0 == c
            ]
            if not any(d <= cfg.max_shift and a <= cfg.max_turn_deg for d, a in same):
                d, a = min(same, default=(math.inf, math.inf))
                return f"a track of class {c + 1} moved {1000 * d:.0f} mm, {a:.1f} deg since the last detection"
        depth = _sparse(depth_m, cfg.stride)
        if depth.shape != self.depth.shape:
            return "the image size changed"
        diff = np.abs(depth - self.depth) > cfg.depth_tol + cfg.depth_tol_per_m * np.maximum(depth, self.depth)
        diff &= (depth > 0) & (self.depth > 0)
        s, m = cfg.stride, cfg.box_margin_px
        for x0, y0, x1, y1 in boxes:  # the tracks' own regions: their objects' motion is the tracks' business
            r0, r1 = max(0, math.floor((y0 - m) / s)), max(0, math.ceil((y1 + m) / s))
            c0, c1 = max(0, math.floor((x0 - m) / s)), max(0, math.ceil((x1 + m) / s))
            diff[r0:r1, c0:c1] = False
        n = int(binary_erosion(diff, np.ones((3, 3), bool), border_value=0).sum())  # the border counts as False
        if n >= cfg.min_changed:
            return f"the depth outside the tracks changed ({n} samples of {s} x {s} px)"
        return None


def _tracks(tracks: list) -> list[tuple[int, np.ndarray, np.ndarray]]:
    return [(int(d.class_idx), np.asarray(d.R_m2c, float), np.asarray(d.t_m2c, float)) for d in tracks]


def _sparse(depth_m, stride: int) -> np.ndarray:
    d = depth_m.detach().cpu().numpy() if hasattr(depth_m, "detach") else np.asarray(depth_m)
    d = np.asarray(d[::stride, ::stride], dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
