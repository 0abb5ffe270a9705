# A 3x2-block campus with two corridor blocks and a plaza.
name: campus_large
kind: campus
blocks_x: 3
blocks_y: 2
block_size_m: [40.0, 32.0]
buildings_per_block: 2
corridor_blocks: 2
plaza_blocks: 1
parking_blocks: 1
safety_barrier_runs: 4
