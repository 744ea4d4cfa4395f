# rgbd-pose synth --config config/synth_wide.yaml: widely randomised training data (keys: model/offline/synth.py
# SynthConfig). Every axis of the robustness suite (config/robustness_suite.yaml) is randomised here,
# inside ranges that the suite's test splits then leave: the camera (focal length, principal point),
# distance and elevation, the objects' appearance (their own material, flat colours, textures, grey),
# distractors (random_urdfs and primitives), floors (procedural and flat), lighting, depth noise models.
focal: [480, 760]
principal_offset: 15
distance: [0.35, 1.0]
elevation_deg: [20, 85]
appearance: mixed
distractor_set: mixed
distractors: [1, 6]
floor: mixed
ambient: [0.2, 0.8]
diffuse: [0.3, 0.9]
specular: [0.0, 0.5]
light_colour_min: 0.55
depth_model: mixed
depth_holes: 0.003
