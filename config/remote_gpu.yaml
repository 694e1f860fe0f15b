# Remote GPU profile: the router, robot_sim, planner and refiner run on the robot host; only
# inference runs on another host (with the GPU). Every link is mutual TLS: the router presents
# certs/router.pem (its subjectAltNames must include the name or IP the GPU host dials) and
# accepts only client certificates signed by certs/ca.pem. Make the files with
#   scripts/make_certs.sh certs robot-host,localhost,127.0.0.1,<robot host IP>
# and copy ca.pem + client-inference*.pem to the GPU host (docs/DEPLOYMENT.md, step by step).
#
# Robot host:  lago up --config config/remote_gpu.yaml        (inference is disabled here)
# GPU host:    LAGO_ZENOH__CONNECT=tls/<robot host>:7447 \
#              LAGO_ZENOH__TLS__CONNECT_CERTIFICATE=certs/client-inference.pem \
#              LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY=certs/client-inference-key.pem \
#              lago serve inference --config config/remote_gpu.yaml
robot_id: r1
zenoh:
  mode: client
  # robot-host services reach the router on loopback, still over TLS (127.0.0.1 is a SAN)
  connect: ["tls/127.0.0.1:7447"]
  multicast_scouting: false
  tls:
    root_ca_certificate: certs/ca.pem
    enable_mtls: true  # needed on clients too, or they send no certificate
    verify_name_on_connect: true
    # default identity (lago status and anything without its own); services override below
    connect_certificate: certs/client-status.pem
    connect_private_key: certs/client-status-key.pem
  # a 10 s lease tolerates short network hiccups between the hosts without dropping the session
  extra: {"transport/link/tx/lease": 10000}
router:
  listen: ["tls/0.0.0.0:7447"]
  config_file: config/zenoh/router_mtls.json5
timing: {dt: 0.1, control_hz: 100, T_p: 16, T_o: 2, T_a: 8, T_f: 4}
limits:
  workspace_lo: [0.25, -0.45, 0.02]
  workspace_hi: [0.80, 0.45, 0.60]
  v_max: 0.6
  a_max: 3.0
services:
  robot_sim:
    params: {driver: sim, task: pick_place, obstacles: true, episodes: 0, clock: realtime}
    env:
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-robot_sim.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-robot_sim-key.pem
  inference:
    enabled: false  # runs on the GPU host (command above)
    params: {checkpoint: checkpoints/pick_place_la_cfg, device: auto, guidance: 1.0}
  planner:
    params: {mode: goal}
    env:
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-planner.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-planner-key.pem
  refiner:
    params: {mode: minco}
    env:
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-refiner.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-refiner-key.pem
