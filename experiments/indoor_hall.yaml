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
    # Children 4 m to each side of a point 1 m past the parent's next stop: ranges 4.14 m to 6.4 m,
    # just inside the AP-L1's 4 m minimum with the margin the error sources need (no MEASURED range
    # may fall below it; with the children abreast of the stop the range would be 4.02 m).
    anchor_stops_ahead: 1
    children:
      - {name: child1, forward_m: 1.0, left_m: 4.0}
      - {name: child2, forward_m: 1.0, left_m: -4.0}
  dance:
    - {move: [child1, child2]}
    - {shoot: [child1, child2]}
    - {move: [parent]}
    - {shoot: [child1, child2], scan: true}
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
paper: {final_error_percent: 1.36, final_error_m: 1.17, distance_traveled_m: 86.21, n_scans: 23, section: "3.2"}
