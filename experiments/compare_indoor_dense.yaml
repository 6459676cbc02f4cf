# CPS vs CPS+ICP vs ICP alone vs dead reckoning, indoor hall, DENSE: a scan at every one of the 23 stops (~4 m apart).
# Run: cpsgraph compare experiments/compare_indoor_dense.yaml --out runs/compare_indoor_dense --trials 20
kind: compare
name: indoor_dense
experiment: indoor_hall.yaml
overrides:
  scanner: {decimation: 4}   # 91 x 180 rays per scan: keeps 20 trials x 7 methods within minutes
landmarks:                   # 360-degree prisms (GRZ122 class; why not corner cubes: experiments/landmark_reflectors.md)
  - {name: LM_west, xy_m: [-5.0, 0.5], height_m: 3.0, reflector: prism_360}
  - {name: LM_east, xy_m: [44.0, 5.0], height_m: 3.0, reflector: prism_360}
  - {name: LM_south, xy_m: [15.0, -4.8], height_m: 3.0, reflector: prism_360}
  - {name: LM_north, xy_m: [10.0, 14.8], height_m: 3.0, reflector: prism_360}
trials: 20
workers: 2
