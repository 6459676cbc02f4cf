# Paper section 2.1 (Figs. 2-3): CPS over 323.9 m with 10 m of climb, final error 0.97 m (0.3 %).
# The paper's run was positioning only; here the parent also scans at every stop.
# Run: cpsgraph run experiments/long_distance.yaml --out runs/long_distance
kind: mapping
name: long_distance
description: >-
  Paper Fig. 1 dance along +x up a 3.1 % grade: children leapfrog to 8 m either side of the middle
  of the parent's next move; one parent move of ~10 m per cycle, a scan at every stop.
scene_file: ../datasets/long_distance.yaml
seed: 1
method: batch
map_voxel_m: 0.1
scanner: {}
scenario:
  name: long_distance
  route:
    waypoints_xy_m: [[0, 0], [323.8, 0]]
    step_m: 10.115
    n_stops: 33
  formation:
    anchor_stops_ahead: 1
    children:
      - {name: child1, forward_m: -5.0, left_m: 8.0}
      - {name: child2, forward_m: -5.0, left_m: -8.0}
  dance: fig1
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
paper: {final_error_percent: 0.3, final_error_m: 0.97, distance_traveled_m: 323.9, section: "2.1"}
