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
paper: {final_error_percent: 0.43, final_error_m: 0.63, distance_traveled_m: 147.7, n_scans: 13, section: "3.3"}
