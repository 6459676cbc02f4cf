# Outdoor block, SPARSE as in paper section 3.3: 13 scans from every second stop (~12 m apart).
kind: compare
name: outdoor_sparse
experiment: outdoor_building.yaml
overrides:
  scanner: {decimation: 4}
landmarks:                   # 360-degree prisms (GRZ122 class; why not corner cubes: experiments/landmark_reflectors.md)
  - {name: LM_sw, xy_m: [-8.0, -7.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_se, xy_m: [50.0, -9.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_e, xy_m: [55.0, 16.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_nw, xy_m: [-11.0, 39.0], height_m: 2.0, reflector: prism_360}
trials: 20
workers: 2
icp:
  min_fitness: 0.35
calibration_train_pairs: 40
calibration_test_pairs: 25
