# Indoor hall (paper §3.2): the parent moved ~39 m in x and ~10 m in y inside it, 23 scans.
# Scene part only; experiment configs reference this file.  World frame ENU, metres, radians.
# The hall spans x -5.5..44.5, y -5..15, z 0..8 (50 x 20 x 8 m).  Pillars stand in two rows near
# the long walls and clutter lines the walls: they occlude the walls in the scans.  The band
# y -1.5..11.5 is kept free so the robots' dance has line of sight.
scene:
  description: "indoor hall 50 x 20 x 8 m, 10 pillars, wall clutter"
  hall: {center_xy_m: [19.5, 5.0], size_xyz_m: [50.0, 20.0, 8.0], base_z_m: 0.0}
  boxes:
    # pillars 0.8 x 0.8 m, floor to ceiling
    - {name: pillar_s0, center_xyz_m: [0.0, -3.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_s1, center_xyz_m: [10.0, -3.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_s2, center_xyz_m: [20.0, -3.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_s3, center_xyz_m: [30.0, -3.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_s4, center_xyz_m: [40.0, -3.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_n0, center_xyz_m: [0.0, 13.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_n1, center_xyz_m: [10.0, 13.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_n2, center_xyz_m: [20.0, 13.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_n3, center_xyz_m: [30.0, 13.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    - {name: pillar_n4, center_xyz_m: [40.0, 13.0, 4.0], size_xyz_m: [0.8, 0.8, 8.0]}
    # clutter: crates, shelves, cabinets, a machine
    - {name: crates_a, center_xyz_m: [5.0, -4.0, 0.6], size_xyz_m: [2.0, 1.5, 1.2], yaw_rad: 0.1}
    - {name: crates_b, center_xyz_m: [33.0, -3.8, 0.75], size_xyz_m: [1.5, 2.0, 1.5], yaw_rad: -0.3}
    - {name: shelf_n, center_xyz_m: [25.0, 14.4, 1.5], size_xyz_m: [6.0, 0.8, 3.0]}
    - {name: pallet_n, center_xyz_m: [16.0, 13.8, 1.0], size_xyz_m: [3.0, 1.5, 2.0], yaw_rad: 0.05}
    - {name: cabinet_w, center_xyz_m: [-4.8, 5.0, 1.0], size_xyz_m: [1.0, 3.0, 2.0]}
    - {name: machine_e, center_xyz_m: [42.5, 7.0, 1.25], size_xyz_m: [2.5, 4.0, 2.5], yaw_rad: 0.2}
    - {name: duct_ceiling, center_xyz_m: [19.5, 12.0, 7.4], size_xyz_m: [48.0, 0.6, 0.6]}
  cylinders:
    - {name: column_w, center_xy_m: [-2.5, -2.5], radius_m: 0.3, height_m: 8.0, base_z_m: 0.0}
    - {name: column_e, center_xy_m: [43.0, 13.0], radius_m: 0.3, height_m: 8.0, base_z_m: 0.0}
terrain:
  z0_m: 0.0
