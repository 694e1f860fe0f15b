# GPU override: inference runs on an NVIDIA GPU (CUDA torch image + a device reservation).
#
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d
#
# Kept out of docker-compose.yml on purpose: Compose does not skip a device reservation it
# cannot satisfy, it fails to start the container ("could not select device driver nvidia").
# So CPU-only hosts use docker-compose.yml alone. The host needs the NVIDIA driver and the
# NVIDIA Container Toolkit.
services:
  inference:
    image: ${DOCKER_LAGO_GPU_IMAGE:-lago:cuda}
    build:
      args:
        TORCH_INDEX: ${TORCH_GPU_INDEX:-https://download.pytorch.org/whl/cu128}
    environment:
      LAGO_SERVICES__INFERENCE__PARAMS__DEVICE: ${LAGO_SERVICES__INFERENCE__PARAMS__DEVICE:-cuda}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
