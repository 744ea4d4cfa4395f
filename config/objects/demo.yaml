# The default object set: meshes shipped with pybullet_data (plus one generated
# cylinder, see below). Schema: docs/data.md.
#   id:       BOP obj_id
#   name:     topic-safe; poses go out on /pose_node/<name>/pose
#   mesh:     a path relative to this file, an absolute path, or pybullet_data:<path>
#   scale:    mesh units -> metres: one number, or [sx, sy, sz]
#   symmetry: none | {continuous_axis: [x, y, z], discrete: [[16 numbers, row-major 4x4, t in m], ...]}
#             (either key or both: a cylinder turns about its axis and flips end over end)
# The model frame is the scaled mesh shifted so that its axis-aligned bounding-box
# centre is the origin (as BOP models are); symmetries are given in that frame.
objects:
  - {id: 1, name: duck, mesh: "pybullet_data:duck.obj", scale: 0.05, symmetry: none}
  - {id: 2, name: mug, mesh: "pybullet_data:objects/mug.obj", scale: 1.0, symmetry: none}
  - {id: 3, name: bunny, mesh: "pybullet_data:bunny.obj", scale: 0.05, symmetry: none}
  - {id: 4, name: teddy, mesh: "pybullet_data:teddy2_VHACD_CHs.obj", scale: 0.12, symmetry: none}
  # A 2 x 2 brick, 63.5 x 46 x 63.5 mm, studs up (+y): quarter turns about y map it onto itself
  # (0.1 mm mean surface distance), so ADD without them would call correct poses wrong.
  - id: 5
    name: lego
    mesh: "pybullet_data:lego/lego.obj"
    scale: 0.2
    symmetry:
      discrete:
        - [0, 0, 1, 0,   0, 1, 0, 0,   -1, 0, 0, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,  0, 1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [0, 0, -1, 0,  0, 1, 0, 0,   1, 0, 0, 0,    0, 0, 0, 1]
  # A jenga block, 75 x 25 x 15 mm: the three 180-degree turns about its axes map it onto itself.
  - id: 6
    name: jenga
    mesh: "pybullet_data:jenga/jenga.obj"
    scale: [0.075, 0.025, 0.015]
    symmetry:
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,  0, 1, 0, 0,    0, 0, -1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,  0, -1, 0, 0,   0, 0, 1, 0,    0, 0, 0, 1]
  # The torus's axis is the mesh's y axis; a half turn about x (across the axis) maps it onto itself too.
  - id: 7
    name: torus
    mesh: "pybullet_data:torus/torus_textured.obj"
    scale: 0.06
    symmetry:
      continuous_axis: [0, 1, 0]
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
  # pybullet_data's toys/cylinder.obj is a half cylinder (shape-sorter piece), so the
  # set ships a generated round one: 48 sections, unit diameter and height, axis z.
  # Axis z; the half turn about x flips it end over end.
  - id: 8
    name: cylinder
    mesh: meshes/cylinder.obj
    scale: [0.05, 0.05, 0.09]
    symmetry:
      continuous_axis: [0, 0, 1]
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
