# The stack inside docker compose with every link mutual TLS (docker-compose.mtls.yml): the
# router listens for TLS only, presents certs/router.pem (its subjectAltNames must include
# "router", the name the containers dial, and any name or IP a remote inference host dials)
# and accepts only client certificates signed by certs/ca.pem. Make the files with
#   scripts/make_certs.sh certs router,localhost,127.0.0.1,<host IP>
# Each container presents its own client certificate (docker-compose.mtls.yml sets the paths);
# the default identity below is the read-only `status` one, for `lago status`.
robot_id: r1
zenoh:
  mode: client
  connect: ["tls/router:7447"]
  multicast_scouting: false  # Docker does not carry multicast between containers anyway
  tls:
    root_ca_certificate: certs/ca.pem
    enable_mtls: true  # needed on clients too, or they send no certificate
    verify_name_on_connect: true
    connect_certificate: certs/client-status.pem
    connect_private_key: certs/client-status-key.pem
  # a 10 s lease tolerates short network hiccups to a remote host without dropping the session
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
    params: {driver: sim, task: pick_place, obstacles: true, episodes: 0, clock: realtime, log_dir: runs/compose/episodes}
  inference:
    params: {checkpoint: checkpoints/pick_place_la_cfg, device: auto, guidance: 1.0}
  planner:
    params: {mode: goal}
  refiner:
    params: {mode: minco}
