# Paper section 3.2: indoor map of a hall by CPS-V, no ICP.  Paper: robots ~4 m apart, the parent
# moved up to 39 m in x and 10 m in y, 23 scans, 86.21 m travelled, final error 1.17 m (1.36 %).
# Run: cpsgraph run experiments/indoor_hall.yaml --out runs/indoor_hall
kind: mapping
name: indoor_hall
description: >-
  Parent drives east along y = 0, north along x = 39, west along y = 10: 22 moves of ~4 m, one scan
  at every stop (23).  Paper section 3.2 end: after the children are shot the parent moves, stops
  and measures TWICE while they stay, so a CPS cycle covers two parent stops.
scene_file: ../datasets/indoor_hall.yaml
seed: 1
method: batch
map_voxel_m: 0.05
scanner: {}               # SICK LMS200 on the yaw table: 361 x 720 rays, 80 m, 10 mm noise
scenario:
  name: indoor_hall
  # terrain: omitted -> the scene file's (flat floor, z = 0)
  route:
    waypoints_xy_m: [[0, 0], [39, 0], [39, 10], [0, 10]]
    step_m: 3.995          # 22 moves -> 86.21 m of chords (corners cut)
    n_stops: 23
  formation:
    # Children 4 m to each side of the parent's next stop: ranges 4.0 m (the AP-L1's minimum) to 5.7 m.
    anchor_stops_ahead: 1
    children:
      - {name: child1, forward_m: 0.0, left_m: 4.0}
      - {name: child2, forward_m: 0.0, left_m: -4.0}
  dance:
    - {move: [child1, child2]}
    - {shoot: [child1, child2]}
    - {move: [parent]}
    - {shoot: [child1, child2], scan: true}
    - {move: [parent]}
    - {shoot: [child1, child2], scan: true}
  # Error sources (paper 2.2, 3.2), the SAME values in all three experiments (one set of robots):
  # 5 mm prism centring per shot, shots levelled with the measured tilt (36" noise + 30" per-stop
  # bias), +15 cm range noise at the 4 m limit fading to 0 at 10 m.  Pure instrument noise: set all
  # to 0 / false (experiments/run_error_sources.py compares them).
  errors:
    prism_centering_sigma_m: 0.005
    inclination_error: true
    tilt_bias_arcsec: 30.0
    short_range_extra_sigma_m: 0.15
    short_range_threshold_m: 10.0
paper: {final_error_percent: 1.36, final_error_m: 1.17, distance_traveled_m: 86.21, n_scans: 23, section: "3.2"}
