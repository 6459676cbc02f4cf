# A reduced comparison for the test suite: 7 stops of the indoor hall, decimated scans, 2 trials.
kind: compare
name: indoor_small
experiment: ../../experiments/indoor_hall.yaml
overrides:
  scanner: {decimation: 6}
  scenario: {route: {n_stops: 7}}
landmarks:                   # 360-degree prisms, as the experiments' comparisons
  - {name: LM_w, xy_m: [-4.0, 5.0], height_m: 2.5, reflector: prism_360}
  - {name: LM_s, xy_m: [20.0, -4.5], height_m: 2.5, reflector: prism_360}
  - {name: LM_n, xy_m: [20.0, 14.5], height_m: 2.5, reflector: prism_360}
trials: 2
workers: 2
calibration_train_pairs: 12
calibration_test_pairs: 8
map_accuracy_points: 5000
