# The process table `curbside up` starts, in order (stopped in reverse).
# restart: never | on-failure | always; max_restarts within restart_window_s, then give up.
# Arguments after the module are the process's own flags (see `python -m MODULE --help`);
# `curbside demo` and `curbside bench nav` add the scenario and the clock mode to the sim's.
router:
  start: true
  endpoint: tcp/127.0.0.1:7447
processes:
  - name: sim
    module: stack.drivers.sim.node
    args: [--camera-rate, "2"]
    restart: on-failure
    max_restarts: 2
  - name: slam
    module: slam.node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
  - name: perception
    module: perception.node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
  - name: mapper
    module: planning.mapper_node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
  - name: planner
    module: planning.planner_node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
  - name: recorder
    module: stack.record
    args: [--use-sim-time]
    restart: on-failure
    max_restarts: 3
