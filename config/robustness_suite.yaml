# The robustness suite: held-out splits of the demo object set whose images differ from the training
# data the way a user's camera and scene do (docs/robustness.md). Each split is a model/offline/synth.py
# SynthConfig on top of the defaults (the shipped checkpoint's training data), with its seed and size;
# `rgbd-pose robustness --data DIR` renders the missing ones and scores a checkpoint on each.
#
# synth_config: a SynthConfig YAML in config/ under the split's own `synth` keys.
# role: test = held out, never used to choose anything; val = for choices (thresholds, epochs, configs).
# Each test split moves one axis beyond both the default training range and the widely randomised
# one (config/synth_wide.yaml); "all" moves every axis at once. Seeds differ from every training seed.
splits:
  val20:  # in distribution: the shipped checkpoint's training generator (docs/training.md)
    role: val
    seed: 4000
    scenes: 20
    images_per_scene: 10
    synth: {}
  test20:
    role: test
    seed: 3000
    scenes: 20
    images_per_scene: 10
    synth: {}
  val_wide:  # the widely randomised training distribution, other scenes
    role: val
    seed: 6000
    scenes: 8
    images_per_scene: 5
    synth_config: synth_wide.yaml
    synth: {}
  val_all:
    role: val
    seed: 6110
    scenes: 8
    images_per_scene: 5
    synth: &all
      width: 848
      height: 480
      cx: 423.5
      cy: 239.5
      focal: [420, 460]
      principal_offset: 25
      distance: [0.6, 1.15]
      elevation_deg: [15, 70]
      appearance: material
      distractor_set: meshes
      distractors: [2, 5]
      floor: images
      ambient: [0.15, 0.5]
      diffuse: [0.5, 1.0]
      specular: [0.3, 0.7]
      light_colour_min: 0.5
      depth_model: structured_light
      depth_holes: 0.005
      objects_per_scene: [4, 8]
      drop_area: 0.2
  test_camera:  # other intrinsics and image size: 848 x 480 (RealSense-like), wider lens, off-centre
    role: test
    seed: 5101
    scenes: 8
    images_per_scene: 5
    synth: {width: 848, height: 480, cx: 423.5, cy: 239.5, focal: [400, 450], principal_offset: 30}
  test_distance:  # farther and lower: 1.0-1.3 m (training 0.45-0.85, wide 0.35-1.0), 12-22 degrees
    role: test
    seed: 5102
    scenes: 8
    images_per_scene: 5
    synth: {distance: [1.0, 1.3], elevation_deg: [12, 22]}
  test_appearance:  # the meshes' own materials and textures: untextured ones white or grey
    role: test
    seed: 5103
    scenes: 8
    images_per_scene: 5
    synth: {appearance: material}
  test_distractors:  # other pybullet_data models as distractors, 3-6 of them
    role: test
    seed: 5104
    scenes: 8
    images_per_scene: 5
    synth: {distractor_set: meshes, distractors: [3, 6]}
  test_floor:  # photographs and pictures as floors (pybullet_data images), not procedural patterns
    role: test
    seed: 5105
    scenes: 8
    images_per_scene: 5
    synth: {floor: images}
  test_lighting:  # dim ambient, strong direct light, glossy highlights, coloured light, always shadows
    role: test
    seed: 5106
    scenes: 8
    images_per_scene: 5
    synth: {ambient: [0.05, 0.15], diffuse: [0.9, 1.0], specular: [0.6, 0.9], light_colour_min: 0.35, shadow: [1, 1]}
  test_depth_structured_light:  # 1.5x the noise, projector shadows, 1% dropped pixels and edge holes
    role: test
    seed: 5107
    scenes: 8
    images_per_scene: 5
    synth: {depth_model: structured_light, depth_noise_scale: 1.5, depth_holes: 0.01}
  test_depth_tof:  # 1.5x the noise, flying pixels at edges, dark surfaces missing, 1% dropped pixels
    role: test
    seed: 5108
    scenes: 8
    images_per_scene: 5
    synth: {depth_model: tof, depth_noise_scale: 1.5, depth_holes: 0.01}
  test_clutter:  # every object, 6-9 distractors, dropped over 15 cm instead of 25: dense occlusion
    role: test
    seed: 5109
    scenes: 8
    images_per_scene: 5
    synth: {objects_per_scene: [7, 8], distractors: [6, 9], drop_area: 0.15}
  test_all:  # every axis shifted at once (the same shifts as val_all, other scenes)
    role: test
    seed: 5110
    scenes: 8
    images_per_scene: 5
    synth: *all
  # fitting data of the detection confidence (rgbd-pose calibrate, model/inference/confidence.py): the two
  # training generators' settings with seeds no other split or training set uses
  calib_wide:
    role: calib
    seed: 7500
    scenes: 24
    images_per_scene: 5
    synth_config: synth_wide.yaml
    synth: {}
  calib_default:
    role: calib
    seed: 7600
    scenes: 24
    images_per_scene: 5
    synth: {}
