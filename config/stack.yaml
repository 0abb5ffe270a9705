# The process table `curbside up` starts, in order (stopped in reverse).
# restart: never | on-failure | always; max_restarts within restart_window_s, then give up.
# Arguments after the module are the process's own flags (see `python -m MODULE --help`).
router:
  start: true
  endpoint: tcp/127.0.0.1:7447
processes:
  - name: sim
    module: stack.drivers.sim.node
    args: []
    restart: on-failure
    max_restarts: 2
  - name: planner
    module: planning.planner_node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
