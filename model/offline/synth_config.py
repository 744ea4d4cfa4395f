"""What a synthetic data set varies: ``SynthConfig`` (every axis along which a user's data can differ
from the training data, docs/data.md) and the kinds each categorical field takes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

APPEARANCES = ("random", "material", "flat", "texture", "grey")
DISTRACTOR_SETS = ("random_urdfs", "primitives", "meshes")
FLOORS = ("procedural", "flat", "images")
DEPTH_MODELS = ("none", "gaussian", "structured_light", "tof")
TRAJECTORIES = ("none", "orbit", "approach", "handheld")
# What ``mixed`` draws from: the kinds of widely randomised training data. "meshes" and
# "images" are left out on purpose, so that the suite's distractor and floor splits show
# families no training set of this package has seen.
MIXED = {
    "appearance": APPEARANCES,
    "distractor_set": ("random_urdfs", "primitives"),
    "floor": ("procedural", "flat"),
    "depth_model": DEPTH_MODELS,
}


def kind_of(field: str, value: str, rng: np.random.Generator) -> str:
    """``value``, or for "mixed" one of MIXED[field] drawn from ``rng``."""
    return MIXED[field][rng.integers(len(MIXED[field]))] if value == "mixed" else value


# pybullet_data models used as the "meshes" distractors, scaled to 4-14 cm (none is a demo object)
DISTRACTOR_MESHES = (
    "soccerball.urdf",
    "cube.urdf",
    "block.urdf",
    "domino/domino.urdf",
    "sphere2red.urdf",
    "tray/traybox.urdf",
    "r2d2.urdf",
    "cube_small.urdf",
    "sphere_small.urdf",
    "table/table.urdf",
    "samurai.urdf",
    "racecar/racecar.urdf",
)
# pybullet_data images used by floor "images"
FLOOR_IMAGES = (
    "table/table.png",
    "tray/tray.jpg",
    "domino/domino.jpg",
    "checker_grid.jpg",
    "laikago/laikago_tex.jpg",
    "roboschool/models_outdoor/stadium/stadium_grass.jpg",
    "racecar/meshes/wheel.jpg",
    "uvmap.png",
    "colors16.png",
    "tex256.png",
    "jenga/jenga.png",
    "duckCM.png",
)


@dataclass(frozen=True)
class SynthConfig:
    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    # per scene, when set: focal length drawn from this range [px] (fx = fy), and the principal
    # point moved by up to this many pixels from (cx, cy) in each direction
    focal: tuple[float, float] | None = None
    principal_offset: float = 0.0
    distance: tuple[float, float] = (0.45, 0.85)  # camera to pile centre [m]
    elevation_deg: tuple[float, float] = (25.0, 80.0)
    objects_per_scene: tuple[int, int] = (3, 8)  # drawn from the set, one instance each
    extra_instances: tuple[int, int] = (0, 0)  # then this many more instances of objects already drawn
    distractors: tuple[int, int] = (1, 4)
    drop_area: float = 0.25  # side of the square the objects are dropped over [m]
    # per object: random = a random flat colour for untextured meshes (for meshes with generated UVs,
    # see pybullet_mesh: a flat colour or a procedural texture, half and half), textured ones keep their
    # texture; material = the mesh's own material or texture (untextured meshes render white/grey);
    # flat = a random flat colour for every object; texture = a random procedural texture;
    # grey = a random grey; mixed = one of these per object
    appearance: str = "random"
    distractor_set: str = "random_urdfs"  # random_urdfs | primitives | meshes | mixed (per distractor)
    floor: str = "procedural"  # procedural | flat | images (pybullet_data pictures) | mixed (per scene)
    ambient: tuple[float, float] = (0.3, 0.7)  # lighting coefficients, drawn per image
    diffuse: tuple[float, float] = (0.4, 0.8)
    specular: tuple[float, float] = (0.0, 0.3)
    light_colour_min: float = 0.7  # each RGB channel of the light's colour in [this, 1]
    shadow: tuple[int, int] = (0, 1)  # shadows off/on, drawn per image from this range
    # none; gaussian = z-dependent noise (~1 mm at 0.5 m); structured_light = disparity quantised to
    # 1/8 px with noise, and the projector's shadow beside depth edges missing; tof = noise growing
    # with depth and darker surfaces, mixed pixels at depth edges; mixed = one of them per image
    depth_model: str = "none"
    depth_noise_scale: float = 1.0  # multiplies the depth model's noise
    depth_holes: float = 0.0  # fraction of pixels zeroed, plus holes at depth edges when > 0
    depth_scale: float = 0.1  # BOP depth png units: 0.1 mm
    near: float = 0.05
    far: float = 5.0
    split: str = "train"
    # camera motion within a scene, its images taken at ``frame_rate`` Hz (a sequence): none = a random view per
    # image; orbit = about the pile at ``orbit_deg_s``; approach = towards it at ``approach_m_s``; handheld = a
    # still view with a hand's drift (a random walk of ``handheld_mm`` per frame in position and aim). One light
    # for the whole sequence; the sensor noise is fresh per image.
    trajectory: str = "none"
    frame_rate: float = 30.0
    orbit_deg_s: float = 20.0
    approach_m_s: float = 0.1
    handheld_mm: float = 0.5

    def __post_init__(self):
        for name, kinds in (
            ("appearance", APPEARANCES),
            ("distractor_set", DISTRACTOR_SETS),
            ("floor", FLOORS),
            ("depth_model", DEPTH_MODELS),
        ):
            value = getattr(self, name)
            if value not in (*kinds, "mixed"):
                raise ValueError(f"SynthConfig.{name} must be one of {(*kinds, 'mixed')}, got {value!r}")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"SynthConfig.trajectory must be one of {TRAJECTORIES}, got {self.trajectory!r}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def synth_config(**overrides) -> SynthConfig:
    """A SynthConfig from plain values (YAML, JSON, flags): lists become the tuples the fields hold, and
    another image size without a principal point puts it at the new image's centre."""
    fields = SynthConfig.__dataclass_fields__
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown SynthConfig fields {unknown}; known: {sorted(fields)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    for size, centre in (("width", "cx"), ("height", "cy")):
        if size in values and centre not in values:
            values[centre] = (values[size] - 1) / 2
    return SynthConfig(**values)
