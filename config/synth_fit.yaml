# The scene generator of `rgbd-pose fit` (rgbd_pose/fit.py FitConfig.synth; keys: model/offline/synth.py
# SynthConfig), for object sets of any kind, textured or not: the camera's size and focal range come from
# FitConfig.cameras. Appearance-agnostic objects (random flat colours, procedural textures, white, grey),
# distances of a tabletop camera, four depth sensor models, touching objects with distractors.
distance: [0.4, 1.5]
elevation_deg: [20, 85]
principal_offset: 15
appearance: mixed
distractor_set: mixed
distractors: [1, 6]
floor: mixed
objects_per_scene: [3, 8]
drop_area: 0.35
ambient: [0.2, 0.8]
diffuse: [0.3, 0.9]
specular: [0.0, 0.5]
light_colour_min: 0.55
depth_model: mixed
depth_holes: 0.003
