# The LAGO stack that `lago up` starts by default: a router and the four services as separate
# processes on this host. Override any value with LAGO_<SECTION>__<KEY>, e.g.
#   LAGO_SERVICES__ROBOT_SIM__PARAMS__EPISODES=0 lago up
robot_id: r1
zenoh:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
router:
  listen: ["tcp/127.0.0.1:7447"]
timing: {dt: 0.1, control_hz: 100, T_p: 16, T_o: 2, T_a: 8, T_f: 4}
limits:
  workspace_lo: [0.25, -0.45, 0.02]
  workspace_hi: [0.80, 0.45, 0.60]
  v_max: 0.6
  a_max: 3.0
services:
  robot_sim:
    params: {task: pick_place, obstacles: true, episodes: 0, clock: realtime}
  inference:
    params: {checkpoint: checkpoints/pick_place_la_cfg, device: auto, guidance: 1.0}
  planner:
    params: {mode: goal}
  refiner:
    params: {mode: minco}
