# Narrow sidewalks (1.2-1.5 m) and high curbs (15-20 cm): the hardest walkway geometry.
name: narrow_walks
kind: campus
blocks_x: 2
blocks_y: 2
block_size_m: [40.0, 30.0]
curb_height_m: [0.15, 0.20]
sidewalk_width_m: [1.2, 1.5]
walkway_width_m: [1.2, 1.6]
corridor_blocks: 1
parking_blocks: 0
