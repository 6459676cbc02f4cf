# Outdoor building block (paper §3.3): outward walls of a building measured from 13 stops,
# parent travel ~148 m around it.  Scene part only; world frame ENU, metres, radians.
# Footprint ~40 x 30 m (x 0..40, y 4..30): a main block, a wing, an annex and a kiosk; a few trees.
# Ground: terrain mesh over x -30..70, y -30..60 (2 m grid), gently sloped (1 % in x, 0.5 % in y).
# Buildings reach 0.5 m below the lowest corner of their footprint and stand their height above
# the highest one.
scene:
  description: "outdoor building block ~40 x 30 m on a gentle slope"
  ground: {min_xy_m: [-30.0, -30.0], max_xy_m: [70.0, 60.0], step_m: 2.0}
  boxes:
    - {name: main, center_xyz_m: [15.00, 12.00, 5.960], size_xyz_m: [30.00, 16.00, 12.880], yaw_rad: 0.0}
    - {name: wing, center_xyz_m: [35.00, 17.00, 4.185], size_xyz_m: [10.00, 26.00, 8.730], yaw_rad: 0.0}
    - {name: annex, center_xyz_m: [7.00, 26.00, 2.450], size_xyz_m: [10.00, 8.00, 5.640], yaw_rad: 0.0}
    - {name: kiosk, center_xyz_m: [19.00, 26.50, 1.573], size_xyz_m: [6.00, 5.00, 3.585], yaw_rad: 0.0}
  cylinders:
    - {name: tree_sw, center_xy_m: [-8.0, -6.0], radius_m: 0.3, height_m: 6.50, base_z_m: -0.610}
    - {name: tree_se, center_xy_m: [50.0, -8.0], radius_m: 0.3, height_m: 6.50, base_z_m: -0.040}
    - {name: tree_ne, center_xy_m: [52.0, 40.0], radius_m: 0.3, height_m: 6.50, base_z_m: 0.220}
    - {name: tree_nw, center_xy_m: [-10.0, 38.0], radius_m: 0.3, height_m: 6.50, base_z_m: -0.410}
    - {name: tree_e, center_xy_m: [54.0, 16.0], radius_m: 0.3, height_m: 6.50, base_z_m: 0.120}
terrain:
  z0_m: 0.0
  slope_x: 0.01
  slope_y: 0.005
