# edgecloud on Docker: a Zenoh router, the cloud tier and the edge tier; the robot stream is a profile.
#   export EDGECLOUD_CLOUD_TOKEN=$(openssl rand -hex 24)
#   docker compose up --build -d
#   docker compose --profile robot run --rm robot          # stream a generated taxiing run over Zenoh
#   mkdir -p runs && EDGECLOUD_UID=$(id -u) docker compose --profile loadtest run --rm loadtest
#                                                          # cost vs loss per policy; report in ./runs/loadtest
#   EDGECLOUD_EDGE_CLOUD_URL=http://cloud-ray:8001 docker compose --profile ray up --build -d
#                                                          # the edge calls the cloud on Ray Serve (2 replicas)
# Every setting is an environment variable (EDGECLOUD_CLOUD_*, EDGECLOUD_EDGE_*); see README.md. The build
# and the images are too: EDGECLOUD_BASE_IMAGE (an image with Python 3.11), EDGECLOUD_TORCH_INDEX_URL,
# EDGECLOUD_IMAGE_PREFIX and EDGECLOUD_IMAGE_TAG (the images' names), EDGECLOUD_ZENOH_IMAGE (the official
# router by default; edgecloud-zenoh:latest is the zenoh library's router, built with --target zenoh).

x-build: &build
  context: .
  dockerfile: deploy/Dockerfile
  args:
    BASE_IMAGE: ${EDGECLOUD_BASE_IMAGE:-python:3.11-slim}
    TORCH_INDEX_URL: ${EDGECLOUD_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}

services:
  zenoh:
    image: ${EDGECLOUD_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["7447:7447"]
    restart: unless-stopped

  cloud:
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-cloud:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: cloud}
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_CLOUD_HOST: 0.0.0.0
      EDGECLOUD_CLOUD_PORT: "8001"
      EDGECLOUD_CLOUD_THREADS: ${EDGECLOUD_CLOUD_THREADS:-2}
      EDGECLOUD_CLOUD_BATCH_MAX_SIZE: ${EDGECLOUD_CLOUD_BATCH_MAX_SIZE:-8}
      EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS: ${EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS:-2}
      EDGECLOUD_CLOUD_ZENOH_ENABLED: "true"
      EDGECLOUD_CLOUD_ZENOH_MODE: client
      EDGECLOUD_CLOUD_ZENOH_CONNECT: '["tcp/zenoh:7447"]'
    ports: ["8001:8001"]
    depends_on:
      zenoh: {condition: service_started}
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "http://127.0.0.1:8001/readyz"]
      interval: 5s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  # The cloud replicated on Ray Serve (a local Ray cluster in the container; one CPU and one torch thread per
  # replica). Point the edge at it with EDGECLOUD_EDGE_CLOUD_URL=http://cloud-ray:8001; the plain cloud stays
  # up as the edge's start-up dependency. Ray's object store lives in /dev/shm, hence shm_size.
  cloud-ray:
    profiles: ["ray"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-cloud-ray:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: cloud-ray}
    command: ["edgecloud-cloud", "--engine", "ray", "--replicas", "${EDGECLOUD_CLOUD_REPLICAS:-2}",
              "--num-cpus", "${EDGECLOUD_CLOUD_RAY_CPUS:-2}"]
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_CLOUD_HOST: 0.0.0.0
      EDGECLOUD_CLOUD_PORT: "8001"
      EDGECLOUD_CLOUD_BATCH_MAX_SIZE: ${EDGECLOUD_CLOUD_BATCH_MAX_SIZE:-8}
      EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS: ${EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS:-2}
    shm_size: 1gb
    ports: ["8002:8001"]
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "http://127.0.0.1:8001/readyz"]
      interval: 5s
      timeout: 3s
      start_period: 120s
      retries: 5
    restart: unless-stopped

  edge:
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-edge:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: edge}
    environment:
      EDGECLOUD_EDGE_HOST: 0.0.0.0
      EDGECLOUD_EDGE_PORT: "8000"
      EDGECLOUD_EDGE_CLOUD_URL: ${EDGECLOUD_EDGE_CLOUD_URL:-http://cloud:8001}
      EDGECLOUD_EDGE_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_EDGE_POLICY: ${EDGECLOUD_EDGE_POLICY:-selector}
      EDGECLOUD_EDGE_ESTIMATOR: ${EDGECLOUD_EDGE_ESTIMATOR:-empirical}
      EDGECLOUD_EDGE_THREADS: ${EDGECLOUD_EDGE_THREADS:-2}
      EDGECLOUD_EDGE_ZENOH_ENABLED: "true"
      EDGECLOUD_EDGE_ZENOH_MODE: client
      EDGECLOUD_EDGE_ZENOH_CONNECT: '["tcp/zenoh:7447"]'
    ports: ["8000:8000"]
    depends_on:
      cloud: {condition: service_healthy}
      zenoh: {condition: service_started}
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "http://127.0.0.1:8000/readyz"]
      interval: 5s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  robot:
    profiles: ["robot"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-edge:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: edge}
    command: ["edgecloud-robot", "--mode", "client", "--connect", "tcp/zenoh:7447", "--frames", "300", "--fps", "10"]
    depends_on:
      edge: {condition: service_healthy}

  loadtest:
    profiles: ["loadtest"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-loadtest:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: loadtest}
    user: ${EDGECLOUD_UID:-10001}
    command: ["edgecloud-loadtest", "run", "--edge", "http://edge:8000", "--cloud", "http://cloud:8001",
              "--frames", "200", "--out", "/runs/loadtest", "--quiet"]
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      HOME: /tmp
      MPLCONFIGDIR: /tmp/matplotlib
    volumes: ["${EDGECLOUD_RUNS:-./runs}:/runs"]
    depends_on:
      edge: {condition: service_healthy}
