# Paper section 3.3: outward walls of a building block measured from 13 stops, sparse views, no ICP.
# Paper: 147.7 m travelled by the parent, final error 0.63 m (0.43 %).
# Run: cpsgraph run experiments/outdoor_building.yaml --out runs/outdoor_building
kind: mapping
name: outdoor_building
description: >-
  Parent drives counter-clockwise around three sides of the block (south, east, north), 6-8 m off
  the walls: 24 moves of ~6.2 m, two parent stops per CPS cycle, a scan at the second (13 scans).
scene_file: ../datasets/outdoor_building.yaml
seed: 1
method: batch
map_voxel_m: 0.1
scanner: {}
scenario:
  name: outdoor_building
  route:
    waypoints_xy_m: [[-6, -4], [46, -4], [46, 36], [-12, 36]]
    step_m: 6.28
    n_stops: 25
  formation:
    anchor_stops_ahead: 1
    children:
      - {name: child1, forward_m: 0.0, left_m: 5.0}    # towards the building
      - {name: child2, forward_m: 0.0, left_m: -12.0}  # open side
  dance:
    - {move: [child1, child2]}
    - {shoot: [child1, child2]}
    - {move: [parent]}
    - {shoot: [child1, child2]}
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
paper: {final_error_percent: 0.43, final_error_m: 0.63, distance_traveled_m: 147.7, n_scans: 13, section: "3.3"}
