# The process table `curbside up` starts, in order (stopped in reverse).
# restart: never | on-failure | always; max_restarts within restart_window_s, then give up.
router:
  start: true
  endpoint: tcp/127.0.0.1:7447
processes: []
