# A 2x2-block campus: roads with 8-20 cm curbs, crossings with lowered curbs, sidewalks
# 1.2-4 m, buildings with doors, a narrow corridor block, a parking lot, street furniture.
name: campus
kind: campus
blocks_x: 2
blocks_y: 2
block_size_m: [45.0, 35.0]
road_width_m: 7.0
curb_height_m: [0.08, 0.20]
sidewalk_width_m: [1.2, 4.0]
buildings_per_block: 2
corridor_blocks: 1
parking_blocks: 1
