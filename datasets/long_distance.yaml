# Long-distance outdoor route: ~324 m along +x with ~10 m of climb (3.1 % grade plus a 0.3 m
# undulation of 90 m wavelength).  Sparse buildings 14-20 m either side of the route and a tree
# every ~25 m, alternating sides, 8-11 m off the route line y = 0.  Scene part only; ENU, m, rad.
# Ground: terrain mesh over x -30..354, y -40..40 (4 m grid; the scanner sees 80 m at most).
scene:
  description: "long outdoor route ~324 m, ~10 m climb, sparse buildings and trees"
  ground: {min_xy_m: [-30.0, -40.0], max_xy_m: [354.0, 40.0], step_m: 4.0}
  boxes:
    - {name: building_0, center_xyz_m: [30.00, 18.00, 3.730], size_xyz_m: [12.00, 8.00, 6.959], yaw_rad: 0.0}
    - {name: building_1, center_xyz_m: [95.00, -19.00, 7.231], size_xyz_m: [16.00, 10.00, 10.161], yaw_rad: 0.0}
    - {name: building_2, center_xyz_m: [160.00, 19.00, 7.119], size_xyz_m: [10.00, 10.00, 6.001], yaw_rad: 0.0}
    - {name: building_3, center_xyz_m: [230.00, -18.00, 10.346], size_xyz_m: [20.00, 8.00, 8.105], yaw_rad: 0.0}
    - {name: building_4, center_xyz_m: [300.00, 20.00, 14.017], size_xyz_m: [14.00, 12.00, 11.094], yaw_rad: 0.0}
  cylinders:
    - {name: tree_00, center_xy_m: [13.4, 8.3], radius_m: 0.25, height_m: 8.70, base_z_m: 0.117}
    - {name: tree_01, center_xy_m: [37.6, -9.7], radius_m: 0.25, height_m: 7.20, base_z_m: 0.775}
    - {name: tree_02, center_xy_m: [63.0, 9.4], radius_m: 0.25, height_m: 8.40, base_z_m: 1.218}
    - {name: tree_03, center_xy_m: [89.3, -8.3], radius_m: 0.25, height_m: 7.60, base_z_m: 2.246}
    - {name: tree_04, center_xy_m: [115.5, 9.3], radius_m: 0.25, height_m: 8.50, base_z_m: 3.299}
    - {name: tree_05, center_xy_m: [138.7, -10.9], radius_m: 0.25, height_m: 8.10, base_z_m: 3.725}
    - {name: tree_06, center_xy_m: [163.8, 10.1], radius_m: 0.25, height_m: 5.50, base_z_m: 4.347}
    - {name: tree_07, center_xy_m: [188.8, -10.9], radius_m: 0.25, height_m: 6.80, base_z_m: 5.452}
    - {name: tree_08, center_xy_m: [215.5, 10.7], radius_m: 0.25, height_m: 7.40, base_z_m: 6.287}
    - {name: tree_09, center_xy_m: [237.2, -10.3], radius_m: 0.25, height_m: 8.30, base_z_m: 6.651}
    - {name: tree_10, center_xy_m: [262.5, 9.1], radius_m: 0.25, height_m: 8.10, base_z_m: 7.483}
    - {name: tree_11, center_xy_m: [288.2, -10.8], radius_m: 0.25, height_m: 8.00, base_z_m: 8.606}
    - {name: tree_12, center_xy_m: [316.5, 8.9], radius_m: 0.25, height_m: 8.40, base_z_m: 9.242}
terrain:
  z0_m: 0.0
  slope_x: 0.030864  # 10 m / 324 m
  slope_y: 0.0
  undulation_amplitude_m: 0.3
  undulation_wavelength_m: 90.0
