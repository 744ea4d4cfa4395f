# The 21 objects of YCB-Video (Xiang et al., RSS 2018), from the YCB Object and Model Set
# (Calli et al., 2015; models CC BY 4.0). Schema: docs/data.md; this set: docs/ycbv.md.
#   id:   the YCB-Video class index (1-21), also BOP YCB-V's obj_id
#   mesh: a file name in the directory that the commands take as --meshes DIR (the meshes are not
#         shipped): the "textured_simple" meshes as PLY, metres, each in its own frame
# The model frame, as for every object set: the mesh shifted so that its axis-aligned bounding-box
# centre is the origin (not the mesh's own frame, which YCB-Video's poses use: docs/ycbv.md gives
# the shift). Symmetries are given in that frame.
#
# Declared: the turns that map the mesh onto itself to a mean surface distance of at most 2.5% of
# the diameter and a 95th percentile of at most 6% (test/test_ycbv.py measures each, in mm). A can
# turns about its axis and flips end over end; a box has its three half turns; the wood block,
# square in section, its eight. The banana, and objects with a spout, handle, nozzle or blade,
# declare none.
# metric: add_s scores the two clamps with ADD-S without a symmetry, as YCB-Video's ADD(-S)
# protocol does (it scores bowl, wood block, both clamps and foam brick with ADD-S).
# The meshes are not the package's to redistribute: a checkpoint carries, besides the 1000 model
# points that every metric uses, only their convex hulls (for the RViz markers).
marker_mesh: convex_hull
objects:
  - id: 1
    name: master_chef_can
    mesh: 002_master_chef_can.ply
    symmetry:
      continuous_axis: [0, 0, 1]
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
  - id: 2
    name: cracker_box
    mesh: 003_cracker_box.ply
    symmetry: &box_halves
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,   0, 1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,   0, -1, 0, 0,   0, 0, 1, 0,   0, 0, 0, 1]
  - {id: 3, name: sugar_box, mesh: 004_sugar_box.ply, symmetry: *box_halves}
  - id: 4
    name: tomato_soup_can
    mesh: 005_tomato_soup_can.ply
    symmetry: &can
      continuous_axis: [0, 0, 1]
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
  - id: 5
    name: mustard_bottle
    mesh: 006_mustard_bottle.ply
    symmetry: &half_z
      discrete:
        - [-1, 0, 0, 0,   0, -1, 0, 0,   0, 0, 1, 0,   0, 0, 0, 1]
  - {id: 6, name: tuna_fish_can, mesh: 007_tuna_fish_can.ply, symmetry: *can}
  # The pudding and gelatin boxes are not boxes end over end (their flips: 5.0 and 3.4 mm mean,
  # 19 and 11 mm at the 95th percentile); the half turn about the thin axis holds.
  - {id: 7, name: pudding_box, mesh: 008_pudding_box.ply, symmetry: *half_z}
  - {id: 8, name: gelatin_box, mesh: 009_gelatin_box.ply, symmetry: *half_z}
  - {id: 9, name: potted_meat_can, mesh: 010_potted_meat_can.ply, symmetry: *box_halves}
  - {id: 10, name: banana, mesh: 011_banana.ply, symmetry: none}
  - {id: 11, name: pitcher_base, mesh: 019_pitcher_base.ply, symmetry: none}
  - {id: 12, name: bleach_cleanser, mesh: 021_bleach_cleanser.ply, symmetry: none}
  - {id: 13, name: bowl, mesh: 024_bowl.ply, symmetry: {continuous_axis: [0, 0, 1]}}
  - {id: 14, name: mug, mesh: 025_mug.ply, symmetry: none}
  - {id: 15, name: power_drill, mesh: 035_power_drill.ply, symmetry: none}
  - id: 16
    name: wood_block
    mesh: 036_wood_block.ply
    symmetry:
      discrete:  # square in x-y: quarter turns about z, and the four flips across it
        - [0, -1, 0, 0,   1, 0, 0, 0,   0, 0, 1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,   0, -1, 0, 0,   0, 0, 1, 0,   0, 0, 0, 1]
        - [0, 1, 0, 0,   -1, 0, 0, 0,   0, 0, 1, 0,   0, 0, 0, 1]
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [0, -1, 0, 0,   -1, 0, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [-1, 0, 0, 0,   0, 1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
        - [0, 1, 0, 0,   1, 0, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
  - {id: 17, name: scissors, mesh: 037_scissors.ply, symmetry: none}
  - id: 18
    name: large_marker
    mesh: 040_large_marker.ply
    symmetry:  # axis y; the cap end and the tail end alike
      continuous_axis: [0, 1, 0]
      discrete:
        - [1, 0, 0, 0,   0, -1, 0, 0,   0, 0, -1, 0,   0, 0, 0, 1]
  - {id: 19, name: large_clamp, mesh: 051_large_clamp.ply, symmetry: none, metric: add_s}
  - {id: 20, name: extra_large_clamp, mesh: 052_extra_large_clamp.ply, symmetry: none, metric: add_s}
  # 53 x 78 x 51 mm: its quarter turns about y (x and z differ by 2 mm) reach 6.1% at the 95th
  # percentile, so only the half turns are declared; YCB-Video's protocol scores it with ADD-S.
  - {id: 21, name: foam_brick, mesh: 061_foam_brick.ply, symmetry: *box_halves}
