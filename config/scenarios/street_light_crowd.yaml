description: "The street with 8 pedestrians; block loop."
world: street
seed: 2
duration_s: 200
crowd: {count: 8}
route: {preset: block_loop, block: [1, 0], speed_mps: 1.0}
# Goals in view from the start (the nearest sign is 27 m away across the road).
goals:
  - text: take me to the bench
    target: {instance_id: 65}  # green bench 5 m ahead
  - text: go to the lamp post
    target: {instance_id: 53}  # black lamp post 9 m ahead
