# Diagnosis of CPS + ICP outdoors (experiments/README.md): outdoor dense with the total station's
# WHITE noise only (EDM, prism, pointing and inclinometer sources off); the scanner's effects as in the experiment.
kind: compare
name: outdoor_dense_white_ts
experiment: outdoor_building.yaml
overrides:
  scanner: {decimation: 4}
  scenario:
    errors:
      edm: {additive_constant_sigma_m: 0.0, cyclic_amplitude_m: 0.0}
      prism: {tilt_effects: false, aim_sigma_deg: 0.0, eccentricity_sigma_m: 0.0, constant_error_sigma_m: 0.0}
      prism_360: {centring_m: 0.0}
      pointing: {sigma_at_target_m: 0.0}
      inclinometer: {levels_shots: false, offset_sigma_arcsec: 0.0, drift_arcsec_per_stop: 0.0}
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
