# The process table `curbside up` starts, in order (stopped in reverse).
# restart: never | on-failure | always; max_restarts within restart_window_s, then give up.
# standby: keep a warm spare (imported, waiting) and hand each restart to it, so a killed
# process is back in well under the 3 s target instead of re-importing everything.
# restart_delay_s 0 for those: a kill -9 is restarted at once (a crash loop still ends after
# max_restarts in restart_window_s); spare_delay_s: the next spare starts that long after the
# restarted process is healthy, so its imports do not slow that process down.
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
    restart_delay_s: 0.0
    standby: true
    spare_delay_s: 3.0
  - name: perception
    module: perception.node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
    restart_delay_s: 0.0
    standby: true
    spare_delay_s: 3.0
    # built with the node, not at import: the spare imports them ahead
    preload: [torch, sentence_transformers, perception.vlm, perception.export, perception.merge]
  - name: mapper
    module: planning.mapper_node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
    restart_delay_s: 0.0
    standby: true
    spare_delay_s: 3.0
  - name: planner
    module: planning.planner_node
    args: [--use-sim-time]
    restart: always
    max_restarts: 5
    restart_delay_s: 0.0
    standby: true
    spare_delay_s: 3.0
  - name: recorder
    module: stack.record
    args: [--use-sim-time]
    restart: on-failure
    max_restarts: 3
    # stopping, it logs what is queued and waits for Rerun to write the file out: a few
    # minutes among a crowd make a recording of a gigabyte or more, whose last seconds took
    # longer than the 2 s default (killed, the file ended in a torn message that Rerun
    # refuses to open; 3 of 9 scenarios of a navigation run)
    stop_timeout_s: 20.0
