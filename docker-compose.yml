# edgecloud on Docker: a Zenoh router, the cloud tier and the edge tier; the robot stream is a profile.
# Every link is TLS and the edge admits only its robots. The Zenoh router takes only the site's users (edge,
# cloud, robot1), each with its password, and its access control lets a robot put only its own frames and
# read only its own answers. One command makes the site's CA, the router's and the services' certificates,
# the robots' tokens, the Zenoh users' passwords and the access control (./certs; EDGECLOUD_CERTS for
# another folder; CERT_ARGS="--robot robot1 --robot robot2" for more robots):
#   make certs
#   export EDGECLOUD_CLOUD_TOKEN=$(openssl rand -hex 24) EDGECLOUD_GID=$(id -g)
#   docker compose up --build -d
#   docker compose --profile robot run --rm robot          # stream a generated taxiing run over Zenoh (TLS)
#   mkdir -p runs && EDGECLOUD_UID=$(id -u) docker compose --profile loadtest run --rm loadtest
#                                                          # cost vs loss per policy; report in ./runs/loadtest
#   EDGECLOUD_EDGE_CLOUD_URL=https://cloud-ray:8001 docker compose --profile ray up --build -d
#                                                          # the edge calls the cloud on Ray Serve (2 replicas)
#   curl --cacert certs/ca.pem -H "authorization: Bearer $(head -1 certs/robot-tokens.txt | cut -d: -f2)" \
#        -H 'content-type: image/png' --data-binary @frame.png https://localhost:8000/v1/infer
# Keys and tokens reach the containers as secrets (/run/secrets/NAME, each service only its own). The
# services run as the images' user (uid 10001) in the group EDGECLOUD_GID, which may read them: make certs
# writes them mode 0640 (the CA's key, never mounted, stays 0600). The services' /metrics (and the edge's
# telemetry and selector admin) answer on their admin ports, published on the host's loopback only
# (127.0.0.1:9000 the edge, 127.0.0.1:9001 the cloud; cloud-ray's Serve proxy has one port).
# Every setting is an environment variable (EDGECLOUD_CLOUD_*, EDGECLOUD_EDGE_*); see README.md. The build
# and the images are too: EDGECLOUD_BASE_IMAGE (an image with Python 3.11), EDGECLOUD_TORCH_INDEX_URL,
# EDGECLOUD_IMAGE_PREFIX and EDGECLOUD_IMAGE_TAG (the images' names), EDGECLOUD_ZENOH_IMAGE (the official
# router by default; edgecloud-zenoh:latest is the zenoh library's router, built with --target zenoh; both
# take the same command).

x-build: &build
  context: .
  dockerfile: deploy/Dockerfile
  args:
    BASE_IMAGE: ${EDGECLOUD_BASE_IMAGE:-python:3.11-slim}
    TORCH_INDEX_URL: ${EDGECLOUD_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}

x-group: &group
  group_add: ["${EDGECLOUD_GID:?set EDGECLOUD_GID=$(id -g), the group that may read the keys of make certs}"]

secrets:
  ca: {file: "${EDGECLOUD_CERTS:-./certs}/ca.pem"}
  router_cert: {file: "${EDGECLOUD_CERTS:-./certs}/router.pem"}
  router_key: {file: "${EDGECLOUD_CERTS:-./certs}/router.key"}
  cloud_cert: {file: "${EDGECLOUD_CERTS:-./certs}/cloud-https.pem"}
  cloud_key: {file: "${EDGECLOUD_CERTS:-./certs}/cloud-https.key"}
  edge_cert: {file: "${EDGECLOUD_CERTS:-./certs}/edge-https.pem"}
  edge_key: {file: "${EDGECLOUD_CERTS:-./certs}/edge-https.key"}
  robot_tokens: {file: "${EDGECLOUD_CERTS:-./certs}/robot-tokens.txt"}
  zenoh_users: {file: "${EDGECLOUD_CERTS:-./certs}/zenoh-users.txt"}
  zenoh_acl: {file: "${EDGECLOUD_CERTS:-./certs}/zenoh-acl.json5"}
  zenoh_edge: {file: "${EDGECLOUD_CERTS:-./certs}/zenoh-edge.password"}
  zenoh_cloud: {file: "${EDGECLOUD_CERTS:-./certs}/zenoh-cloud.password"}
  zenoh_robot1: {file: "${EDGECLOUD_CERTS:-./certs}/zenoh-robot1.password"}

services:
  zenoh:
    image: ${EDGECLOUD_ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    <<: *group
    # the site's access control as zenohd's configuration file (zenoh reads one by its extension); TLS and
    # the users' passwords by --cfg
    command: ["-c", "/run/secrets/zenoh_acl.json5", "--listen", "tls/0.0.0.0:7447", "--no-multicast-scouting",
              "--cfg", 'transport/link/tls/listen_certificate:"/run/secrets/router_cert"',
              "--cfg", 'transport/link/tls/listen_private_key:"/run/secrets/router_key"',
              "--cfg", 'transport/auth/usrpwd/dictionary_file:"/run/secrets/zenoh_users"']
    secrets: [router_cert, router_key, zenoh_users, {source: zenoh_acl, target: zenoh_acl.json5}]
    ports: ["7447:7447"]
    restart: unless-stopped

  cloud:
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-cloud:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: cloud}
    <<: *group
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_CLOUD_HOST: 0.0.0.0
      EDGECLOUD_CLOUD_PORT: "8001"
      EDGECLOUD_CLOUD_TLS_CERT: /run/secrets/cloud_cert
      EDGECLOUD_CLOUD_TLS_KEY: /run/secrets/cloud_key
      EDGECLOUD_CLOUD_ADMIN_PORT: "9001"
      EDGECLOUD_CLOUD_THREADS: ${EDGECLOUD_CLOUD_THREADS:-2}
      EDGECLOUD_CLOUD_BATCH_MAX_SIZE: ${EDGECLOUD_CLOUD_BATCH_MAX_SIZE:-8}
      EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS: ${EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS:-2}
      EDGECLOUD_CLOUD_ZENOH_ENABLED: "true"
      EDGECLOUD_CLOUD_ZENOH_MODE: client
      EDGECLOUD_CLOUD_ZENOH_CONNECT: '["tls/zenoh:7447"]'
      EDGECLOUD_CLOUD_ZENOH_TLS_ROOT_CA: /run/secrets/ca
      EDGECLOUD_CLOUD_ZENOH_USER: cloud
      EDGECLOUD_CLOUD_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_cloud
    secrets: [ca, cloud_cert, cloud_key, zenoh_cloud]
    ports: ["8001:8001", "127.0.0.1:9001:9001"]
    depends_on:
      zenoh: {condition: service_started}
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "--service", "cloud"]
      interval: 5s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  # The cloud replicated on Ray Serve (a local Ray cluster in the container; one CPU and one torch thread per
  # replica), over HTTPS too. Point the edge at it with EDGECLOUD_EDGE_CLOUD_URL=https://cloud-ray:8001 (its
  # certificate is the cloud's, which names cloud-ray); the plain cloud stays up as the edge's start-up
  # dependency. Ray's object store lives in /dev/shm, hence shm_size.
  cloud-ray:
    profiles: ["ray"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-cloud-ray:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: cloud-ray}
    <<: *group
    command: ["edgecloud-cloud", "--engine", "ray", "--replicas", "${EDGECLOUD_CLOUD_REPLICAS:-2}",
              "--num-cpus", "${EDGECLOUD_CLOUD_RAY_CPUS:-2}"]
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_CLOUD_HOST: 0.0.0.0
      EDGECLOUD_CLOUD_PORT: "8001"
      EDGECLOUD_CLOUD_TLS_CERT: /run/secrets/cloud_cert
      EDGECLOUD_CLOUD_TLS_KEY: /run/secrets/cloud_key
      EDGECLOUD_CLOUD_BATCH_MAX_SIZE: ${EDGECLOUD_CLOUD_BATCH_MAX_SIZE:-8}
      EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS: ${EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS:-2}
    secrets: [cloud_cert, cloud_key]
    shm_size: 1gb
    ports: ["8002:8001"]
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "--service", "cloud"]
      interval: 5s
      timeout: 3s
      start_period: 120s
      retries: 5
    restart: unless-stopped

  edge:
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-edge:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: edge}
    <<: *group
    environment:
      EDGECLOUD_EDGE_HOST: 0.0.0.0
      EDGECLOUD_EDGE_PORT: "8000"
      EDGECLOUD_EDGE_TLS_CERT: /run/secrets/edge_cert
      EDGECLOUD_EDGE_TLS_KEY: /run/secrets/edge_key
      EDGECLOUD_EDGE_ROBOT_TOKENS_FILE: /run/secrets/robot_tokens
      EDGECLOUD_EDGE_ADMIN_PORT: "9000"
      EDGECLOUD_EDGE_CLOUD_URL: ${EDGECLOUD_EDGE_CLOUD_URL:-https://cloud:8001}
      EDGECLOUD_EDGE_CLOUD_CA: /run/secrets/ca
      EDGECLOUD_EDGE_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      EDGECLOUD_EDGE_POLICY: ${EDGECLOUD_EDGE_POLICY:-selector}
      EDGECLOUD_EDGE_ESTIMATOR: ${EDGECLOUD_EDGE_ESTIMATOR:-empirical}
      EDGECLOUD_EDGE_THREADS: ${EDGECLOUD_EDGE_THREADS:-1}
      EDGECLOUD_EDGE_ZENOH_ENABLED: "true"
      EDGECLOUD_EDGE_ZENOH_MODE: client
      EDGECLOUD_EDGE_ZENOH_CONNECT: '["tls/zenoh:7447"]'
      EDGECLOUD_EDGE_ZENOH_TLS_ROOT_CA: /run/secrets/ca
      EDGECLOUD_EDGE_ZENOH_USER: edge
      EDGECLOUD_EDGE_ZENOH_PASSWORD_FILE: /run/secrets/zenoh_edge
    secrets: [ca, edge_cert, edge_key, robot_tokens, zenoh_edge]
    ports: ["8000:8000", "127.0.0.1:9000:9000"]
    depends_on:
      cloud: {condition: service_healthy}
      zenoh: {condition: service_started}
    healthcheck:
      test: ["CMD", "python", "-m", "serving.healthcheck", "--service", "edge"]
      interval: 5s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  robot:
    profiles: ["robot"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-edge:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: edge}
    <<: *group
    command: ["edgecloud-robot", "--mode", "client", "--connect", "tls/zenoh:7447", "--tls-root-ca",
              "/run/secrets/ca", "--robot", "robot1", "--user", "robot1", "--password-file",
              "/run/secrets/zenoh_robot1", "--frames", "300", "--fps", "10"]
    secrets: [ca, zenoh_robot1]
    depends_on:
      edge: {condition: service_healthy}

  loadtest:
    profiles: ["loadtest"]
    image: ${EDGECLOUD_IMAGE_PREFIX:-edgecloud}-loadtest:${EDGECLOUD_IMAGE_TAG:-latest}
    build: {<<: *build, target: loadtest}
    user: ${EDGECLOUD_UID:-10001}
    <<: *group
    command: ["edgecloud-loadtest", "run", "--edge", "https://edge:8000", "--cloud", "https://cloud:8001",
              "--ca", "/run/secrets/ca", "--robot-token-file", "/run/secrets/robot_tokens",
              "--frames", "200", "--out", "/runs/loadtest", "--quiet"]
    environment:
      EDGECLOUD_CLOUD_TOKEN: ${EDGECLOUD_CLOUD_TOKEN:?set EDGECLOUD_CLOUD_TOKEN to a secret}
      HOME: /tmp
      MPLCONFIGDIR: /tmp/matplotlib
    secrets: [ca, robot_tokens]
    volumes: ["${EDGECLOUD_RUNS:-./runs}:/runs"]
    depends_on:
      edge: {condition: service_healthy}
