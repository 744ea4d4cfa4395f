# The YCB-Video set's synthetic suite (docs/ycbv.md): held-out splits for a checkpoint made by
# `rgbd-pose fit --objects config/objects/ycbv.yaml` with the default FitConfig (rgbd_pose/fit.py).
#   rgbd-pose robustness --suite config/robustness_suite_ycbv.yaml --objects config/objects/ycbv.yaml \
#       --meshes DIR --data data/ycbv_suite --checkpoint checkpoints/ycbv --out eval/ycbv_suite
# Each split is a SynthConfig on top of model/offline/synth.py's defaults. The in-distribution
# splits use the fit's generator (synth_fit.yaml, one camera family each) with seeds of their own;
# "all" moves every axis beyond the fit's ranges at once. Seeds differ from the fit's (9100-9102).
splits:
  val_ycbv:  # for choices: the fit's generator, 640 x 480
    role: val
    seed: 9300
    scenes: 8
    images_per_scene: 5
    synth_config: synth_fit.yaml
    synth: {width: 640, height: 480, focal: [480, 720]}
  test_ycbv:  # in distribution, 640 x 480
    role: test
    seed: 9310
    scenes: 12
    images_per_scene: 5
    synth_config: synth_fit.yaml
    synth: {width: 640, height: 480, focal: [480, 720]}
  test_ycbv_hd:  # in distribution, 1280 x 720
    role: test
    seed: 9320
    scenes: 8
    images_per_scene: 5
    synth_config: synth_fit.yaml
    synth: {width: 1280, height: 720, focal: [600, 1100]}
  val_ycbv_all:
    role: val
    seed: 9330
    scenes: 8
    images_per_scene: 5
    synth: &all
      width: 848  # another sensor size; the focal length below the 640 x 480 family's, the centre further off
      height: 480
      cx: 423.5
      cy: 239.5
      focal: [420, 460]
      principal_offset: 25
      distance: [1.2, 1.7]  # the far end beyond 1.5 m
      elevation_deg: [12, 40]  # low views, below the fit's 20 on the low end
      appearance: material  # white or grey: one of the fit's kinds (none lies outside them), the least to go by
      distractor_set: meshes  # a family no training set has
      distractors: [3, 7]
      floor: images  # likewise
      ambient: [0.1, 0.3]
      diffuse: [0.5, 1.0]
      specular: [0.5, 0.8]
      light_colour_min: 0.45
      depth_model: tof
      depth_holes: 0.008
      objects_per_scene: [6, 10]
      drop_area: 0.25  # more touching and occlusion than the fit's 0.35
  test_ycbv_all:  # every axis shifted at once (the same shifts as val_ycbv_all, other scenes)
    role: test
    seed: 9340
    scenes: 12
    images_per_scene: 5
    synth: *all
