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
  # Error sources beyond the AP-L1's datasheet (cpsgraph/sim/error_sources.py, sources cited there),
  # the SAME plausible values in all three experiments (one set of robots), none fitted to the paper:
  # EDM zero error 2 mm per campaign and 2 mm cyclic error (10 m period); corner cubes (t 47.5 mm,
  # n 1.517, pivot 42 mm) seen off their axis, aimed to 2 deg, 1 mm eccentric, constants wrong by
  # 1 mm; 1 mm pointing at the prism; shots levelled with the measured tilt, whose zero offset is
  # 30" per axis per campaign and drifts 2" per stop.  Pure instrument noise: every field at its default
  # (python -m cpsgraph.studies.error_sources compares them one at a time).
  errors:
    edm: {additive_constant_sigma_m: 0.002, cyclic_amplitude_m: 0.002, cyclic_period_m: 10.0}
    prism: {tilt_effects: true, aim_sigma_deg: 2.0, eccentricity_sigma_m: 0.001, constant_error_sigma_m: 0.001}
    prism_360: {centring_m: 0.002}   # landmarks (compare_*.yaml): Leica GRZ122 centring accuracy 2.0 mm
    pointing: {sigma_at_target_m: 0.001}
    inclinometer: {levels_shots: true, offset_sigma_arcsec: 30.0, drift_arcsec_per_stop: 2.0}
    # LMS200 (cpsgraph/sim/scan.py): 15 mm systematic range error (datasheet typ.), mixed pixels of a
    # 4.4 mrad beam at edges; yaw table: optical centre 5 mm off the axis, 0.01 deg encoder error.
    scanner: {range_bias_m: 0.015, beam_divergence_mrad: 4.4, axis_offset_m: [0.005, 0.0, 0.0], encoder_sigma_deg: 0.01}
paper: {final_error_percent: 0.3, final_error_m: 0.97, distance_traveled_m: 323.9, section: "2.1"}
