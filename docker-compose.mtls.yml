# Mutual-TLS layout: every link to the router is TLS with a client certificate, and inference
# sits on a network of its own (`gpu`) that reaches nothing but the router, as a remote GPU
# host would. Use it whenever the router is reachable from beyond this host:
#
#   scripts/make_certs.sh certs router,localhost,127.0.0.1,<host IP>   # SANs: names clients dial
#   DOCKER_LAGO_BIND=0.0.0.0 docker compose -f docker-compose.yml -f docker-compose.mtls.yml up -d
#
# The router listens for TLS only (config/compose_mtls.yaml, config/zenoh/router_mtls.json5)
# and refuses a client whose certificate the CA did not sign, one without a certificate, and
# plain TCP. ./certs (DOCKER_LAGO_CERTS) is mounted read-only; the containers run as uid 1000,
# which must be able to read the keys (make_certs.sh writes them mode 600: chown them to 1000,
# or run make_certs.sh as that user). A remote inference host runs the same image with
# config/compose_mtls.yaml, LAGO_ZENOH__CONNECT=tls/<this host>:7447 and its certificate
# (docs/DEPLOYMENT.md).
#
# Each `command` is `lago` + the argv that lago.launcher.stack_commands() yields for
# config/compose_mtls.yaml; tests/deploy/test_compose.py fails if the two drift apart.

x-mtls: &mtls
  LAGO_CONFIG: config/compose_mtls.yaml
  LAGO_ROBOT_ID:

x-certs: &certs
  - ${DOCKER_LAGO_CERTS:-./certs}:/app/certs:ro

services:
  router:
    command: ["lago", "router", "--config", "config/compose_mtls.yaml"]
    environment:
      <<: *mtls
    volumes: *certs
    networks: [default, gpu]
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "router", "--config", "config/compose_mtls.yaml"]

  robot_sim:
    command: ["lago", "serve", "robot_sim", "--config", "config/compose_mtls.yaml"]
    environment:
      <<: *mtls
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-robot_sim.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-robot_sim-key.pem
    volumes: *certs
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "robot_sim", "--config", "config/compose_mtls.yaml"]

  inference:
    command: ["lago", "serve", "inference", "--config", "config/compose_mtls.yaml"]
    environment:
      <<: *mtls
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-inference.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-inference-key.pem
    volumes: *certs
    networks: [gpu]
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "inference", "--config", "config/compose_mtls.yaml"]

  planner:
    command: ["lago", "serve", "planner", "--config", "config/compose_mtls.yaml"]
    environment:
      <<: *mtls
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-planner.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-planner-key.pem
    volumes: *certs
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "planner", "--config", "config/compose_mtls.yaml"]

  refiner:
    command: ["lago", "serve", "refiner", "--config", "config/compose_mtls.yaml"]
    environment:
      <<: *mtls
      LAGO_ZENOH__TLS__CONNECT_CERTIFICATE: certs/client-refiner.pem
      LAGO_ZENOH__TLS__CONNECT_PRIVATE_KEY: certs/client-refiner-key.pem
    volumes: *certs
    healthcheck:
      test: ["CMD", "lago", "status", "--service", "refiner", "--config", "config/compose_mtls.yaml"]

networks:
  gpu: {}
