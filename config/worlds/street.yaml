# One street between two blocks: the simplest world (empty-street baseline).
name: street
kind: campus
blocks_x: 2
blocks_y: 1
block_size_m: [40.0, 30.0]
buildings_per_block: 1
corridor_blocks: 0
parking_blocks: 0
safety_barrier_runs: 1
