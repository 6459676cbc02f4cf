# Diagnosis of CPS + ICP outdoors (experiments/README.md): outdoor dense with an IDEAL scanner (no
# range bias, no mixed pixels, no yaw-table errors); the total station's error sources as in the experiment.
kind: compare
name: outdoor_dense_ideal_scanner
experiment: outdoor_building.yaml
overrides:
  scanner: {decimation: 4}
  scenario:
    errors:
      scanner: {range_bias_m: 0.0, beam_divergence_mrad: 0.0, axis_offset_m: [0.0, 0.0, 0.0], encoder_sigma_deg: 0.0}
    dance:
      - {move: [child1, child2]}
      - {shoot: [child1, child2]}
      - {move: [parent]}
      - {shoot: [child1, child2], scan: true}
      - {move: [parent]}
      - {shoot: [child1, child2], scan: true}
landmarks:                   # 360-degree prisms (GRZ122 class; why not corner cubes: experiments/landmark_reflectors.md)
  - {name: LM_sw, xy_m: [-8.0, -7.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_se, xy_m: [50.0, -9.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_e, xy_m: [55.0, 16.0], height_m: 2.0, reflector: prism_360}
  - {name: LM_nw, xy_m: [-11.0, 39.0], height_m: 2.0, reflector: prism_360}
trials: 10
methods: [cps, cps_icp]
workers: 2
icp:
  min_fitness: 0.35        # outdoors most points are ground or far walls: good pairs score 0.4-0.9
calibration_train_pairs: 40
calibration_test_pairs: 25
