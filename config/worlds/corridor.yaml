# A long featureless corridor (uniform walls, ceiling): degenerate along its axis for SLAM.
name: corridor
kind: corridor
corridor_length_m: 80.0
corridor_width_fixed_m: 2.4
corridor_height_m: 3.0
corridor_features: false
