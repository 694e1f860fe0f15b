# The LAGO stack in containers: one container per process, the same commands `lago up` runs.
#
#   docker compose build                     # one image (CPU torch), see docker/Dockerfile
#   docker compose up -d                     # router, robot_sim, inference, planner, refiner
#   docker compose ps                        # health: `lago status --service NAME` (router too)
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d   # inference on a GPU
#   docker compose -f docker-compose.yml -f docker-compose.mtls.yml up -d  # every link mutual TLS
#
# The router is published on the host's loopback only: plain TCP with no authentication must not
# be reachable from the network, since whoever reaches it can command the robot. To serve a
# remote inference host, use the mTLS layout (docker-compose.mtls.yml) and DOCKER_LAGO_BIND=0.0.0.0;
# DOCKER_LAGO_BIND=0.0.0.0 without it is an explicit opt-out (docs/DEPLOYMENT.md).
#
# Each `command` is `lago` + the argv that lago.launcher.stack_commands() yields for
# config/compose.yaml; tests/deploy/test_compose.py fails if the two drift apart.
# Configuration: config/compose.yaml inside the image, overridden by LAGO_<SECTION>__<KEY>
# variables passed through from the shell (listed below), e.g.
#   LAGO_SERVICES__ROBOT_SIM__PARAMS__DRIVER=ideal docker compose up -d
# Compose-only settings use other names (a LAGO_* variable must be a stack-config key, or
# every `lago` command run in that shell refuses its config): DOCKER_LAGO_IMAGE,
# DOCKER_LAGO_GPU_IMAGE, DOCKER_LAGO_BIND, DOCKER_LAGO_PORT, DOCKER_LAGO_RUNS,
# DOCKER_LAGO_CERTS, BASE_IMAGE, TORCH_SPEC, TORCH_INDEX, TORCH_FIND_LINKS, TORCH_GPU_INDEX.
# Mounted: ./checkpoints (read-only; the policy), ./runs (episode logs, written by uid 1000:
# the containers run as that unprivileged user, so runs/ must be writable by it).

x-lago: &lago
  image: ${DOCKER_LAGO_IMAGE:-lago:cpu}
  build:
    context: .
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
      TORCH_SPEC: ${TORCH_SPEC:-torch==2.13.0}
      TORCH_INDEX: ${TORCH_INDEX-https://download.pytorch.org/whl/cpu}
      TORCH_FIND_LINKS: ${TORCH_FIND_LINKS:-}
  restart: unless-stopped
  init: true  # a real PID 1: signals reach lago, zombies are reaped
  stop_grace_period: 10s
  # a key without a value passes the variable of the shell that runs compose through; unset
  # there, it stays unset in the container and config/compose.yaml's value holds
  environment: &lago-env
    LAGO_CONFIG: config/compose.yaml
    LAGO_ROBOT_ID:
  volumes:
    - ./checkpoints:/app/checkpoints:ro
    - ${DOCKER_LAGO_RUNS:-./runs}:/app/runs

x-health: &health
  interval: 15s
  timeout: 10s
  retries: 3
  start_period: 60s

services:
  router:
    <<: *lago
    command: ["lago", "router", "--config", "config/compose.yaml"]
    ports:
      # loopback only by default (see the top of this file)
      - "${DOCKER_LAGO_BIND:-127.0.0.1}:${DOCKER_LAGO_PORT:-7447}:7447"
    healthcheck:
      # the router has no liveliness token of its own: `lago status` lists it as alive when its
      # client session reaches the router (tests/deploy/test_status.py runs these commands)
      test: ["CMD", "lago", "status", "--service", "router", "--config", "config/compose.yaml"]
      <<: *health
      start_period: 10s

  robot_sim:
    <<: *lago
    command: ["lago", "serve", "robot_sim", "--config", "config/compose.yaml"]
    environment:
      <<: *lago-env
      LAGO_SERVICES__ROBOT_SIM__PARAMS__DRIVER:
      LAGO_SERVICES__ROBOT_SIM__PARAMS__TASK:
      LAGO_SERVICES__ROBOT_SIM__PARAMS__OBSTACLES:
      LAGO_SERVICES__ROBOT_SIM__PARAMS__CLOCK:
      LAGO_SERVICES__ROBOT_SIM__PARAMS__EPISODES:
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "robot_sim", "--config", "config/compose.yaml"]
      <<: *health

  inference:
    <<: *lago
    command: ["lago", "serve", "inference", "--config", "config/compose.yaml"]
    environment:
      <<: *lago-env
      LAGO_SERVICES__INFERENCE__PARAMS__CHECKPOINT:
      LAGO_SERVICES__INFERENCE__PARAMS__DEVICE:
      LAGO_SERVICES__INFERENCE__PARAMS__GUIDANCE:
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "inference", "--config", "config/compose.yaml"]
      <<: *health

  planner:
    <<: *lago
    command: ["lago", "serve", "planner", "--config", "config/compose.yaml"]
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "planner", "--config", "config/compose.yaml"]
      <<: *health

  refiner:
    <<: *lago
    command: ["lago", "serve", "refiner", "--config", "config/compose.yaml"]
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "refiner", "--config", "config/compose.yaml"]
      <<: *health
