# Long outdoor route (324 m, 10 m climb), DENSE: a scan at every one of the 33 stops (~10 m apart).
kind: compare
name: long_dense
experiment: long_distance.yaml
overrides:
  scanner: {decimation: 4}
landmarks:                   # 360-degree prisms (GRZ122 class; why not corner cubes: experiments/landmark_reflectors.md)
  - {name: LM_000, xy_m: [2.0, 25.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_080, xy_m: [80.0, -25.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_160, xy_m: [160.0, 25.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_240, xy_m: [240.0, -25.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_320, xy_m: [322.0, 25.0], height_m: 2.0, reflector: prism_360}
trials: 20
workers: 2
icp:
  min_fitness: 0.35        # mostly ground and trees: good pairs 10 m apart score 0.4-0.8
calibration_train_pairs: 40
calibration_test_pairs: 25
