# Indoor hall, SPARSE: a scan at every 4th scan stop (7 scans, ~16 m apart, little overlap).
kind: compare
name: indoor_sparse
experiment: indoor_hall.yaml
overrides:
  scanner: {decimation: 4}
  scenario: {scan_stride: 4}
landmarks:                   # 360-degree prisms (GRZ122 class; why not corner cubes: experiments/landmark_reflectors.md)
  - {name: LM_west, xy_m: [-5.0, 0.5], height_m: 3.0, reflector: prism_360}
  - {name: LM_east, xy_m: [44.0, 5.0], height_m: 3.0, reflector: prism_360}
  - {name: LM_south, xy_m: [15.0, -4.8], height_m: 3.0, reflector: prism_360}
  - {name: LM_north, xy_m: [10.0, 14.8], height_m: 3.0, reflector: prism_360}
trials: 20
workers: 2
