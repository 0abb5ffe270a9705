# A narrow indoor corridor with doors and signs, for dense crowds.
name: corridor_narrow
kind: corridor
corridor_length_m: 40.0
corridor_width_fixed_m: 1.8
corridor_height_m: 3.0
corridor_features: true
