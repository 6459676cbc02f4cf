# Outdoor block, DENSE: a scan at every one of the 25 parent stops (~6 m apart).
kind: compare
name: outdoor_dense
experiment: outdoor_building.yaml
overrides:
  scanner: {decimation: 4}
  scenario:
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
trials: 20
workers: 2
icp:
  min_fitness: 0.35        # outdoors most points are ground or far walls: good pairs score 0.4-0.9
calibration_train_pairs: 40
calibration_test_pairs: 25
