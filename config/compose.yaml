# The stack inside docker compose (docker-compose.yml runs one container per process).
# Every service is a client of the router container, reached by its compose service name;
# the router listens on all interfaces of its container. Override any value with
# LAGO_<SECTION>__<KEY> in the container environment (docker-compose.yml passes the common ones).
robot_id: r1
zenoh:
  mode: client
  connect: ["tcp/router:7447"]
  multicast_scouting: false  # Docker does not carry multicast between containers anyway
router:
  listen: ["tcp/0.0.0.0:7447"]
timing: {dt: 0.1, control_hz: 100, T_p: 16, T_o: 2, T_a: 8, T_f: 4}
limits:
  workspace_lo: [0.25, -0.45, 0.02]
  workspace_hi: [0.80, 0.45, 0.60]
  v_max: 0.6
  a_max: 3.0
services:
  robot_sim:
    # driver: sim (MuJoCo) | ideal (kinematic arm) | package.module:Class (hardware)
    params: {driver: sim, task: pick_place, obstacles: true, episodes: 0, clock: realtime, log_dir: runs/compose/episodes}
  inference:
    params: {checkpoint: checkpoints/pick_place_la_cfg, device: auto, guidance: 1.0}
  planner:
    params: {mode: goal}
  refiner:
    params: {mode: minco}
