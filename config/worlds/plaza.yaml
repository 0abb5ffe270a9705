# One large paved plaza block, open space for aggressive manoeuvres.
name: plaza
kind: campus
blocks_x: 1
blocks_y: 1
block_size_m: [50.0, 50.0]
buildings_per_block: 0
corridor_blocks: 0
parking_blocks: 0
plaza_blocks: 1
safety_barrier_runs: 1
