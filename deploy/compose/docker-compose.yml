# All-in-one bridgecam with Docker Compose: a router plus the five services, each its own container.
# Example only: docker is not available where bridgecam is developed, so this file is checked for syntax
# (tests/test_deploy_configs.py), not run.
#
#   for s in capture detect compensate store view; do
#     docker build -f deploy/compose/Dockerfile --build-arg SERVICE=$s -t bridgecam-$s:0.2.0 .; done
#   BRIDGECAM_SITE_FILE=./examples/site-folder.toml docker compose -f deploy/compose/docker-compose.yml up
#
# Shared memory: zenoh moves full frames between co-located processes through POSIX shared memory in
# /dev/shm. Containers only share it when they share an IPC namespace, so every service joins the router's
# (ipc: "service:router"), and /dev/shm is sized above Docker's 64 MB default (shm_size).
# Pier/central split: run only `router` + `capture` at the pier with deploy/profiles/pier.json5, and the
# rest centrally with deploy/profiles/central.json5 (see docs/deployment.md).

x-service: &service
  restart: unless-stopped
  ipc: "service:router"
  depends_on: [router]
  environment:
    BRIDGECAM_ZENOH_CONNECT: tcp/router:7447
    BRIDGECAM_LOG: INFO
  volumes:
    - ${BRIDGECAM_SITE_FILE:-./site.toml}:/etc/bridgecam/site.toml:ro

services:
  router:
    image: bridgecam-capture:0.2.0  # the smallest image; the router comes with services/common
    restart: unless-stopped
    ipc: shareable
    shm_size: "1gb"
    command: [router, --config, /opt/bridgecam/deploy/router/router.json5, --listen, "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  capture:
    <<: *service
    image: bridgecam-capture:0.2.0
    # --state-dir: a live camera's frame numbering survives the container (a restart never reuses a seq)
    command: [capture, /etc/bridgecam/site.toml, --connect, tcp/router:7447, --state-dir, /data/state]
    volumes:
      - ${BRIDGECAM_SITE_FILE:-./site.toml}:/etc/bridgecam/site.toml:ro
      - state-data:/data/state
    # A live camera: pass the device through, e.g.
    # devices: ["/dev/video0:/dev/video0"]

  detect:
    <<: *service
    image: bridgecam-detect:0.2.0
    command: [detect, /etc/bridgecam/site.toml, --connect, tcp/router:7447]

  compensate:
    <<: *service
    image: bridgecam-compensate:0.2.0
    # --state-dir: each unit's datum survives the container (a restart never moves the zero)
    command: [compensate, /etc/bridgecam/site.toml, --connect, tcp/router:7447, --state-dir, /data/state]
    volumes:
      - ${BRIDGECAM_SITE_FILE:-./site.toml}:/etc/bridgecam/site.toml:ro
      - state-data:/data/state

  store:
    <<: *service
    image: bridgecam-store:0.2.0
    command: [store, /etc/bridgecam/site.toml, --connect, tcp/router:7447, --root, /data/store]
    # S3 instead of the volume:  --root s3://bucket/prefix --s3-endpoint http://minio:9000
    # with AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY in an env_file.
    volumes:
      - ${BRIDGECAM_SITE_FILE:-./site.toml}:/etc/bridgecam/site.toml:ro
      - store-data:/data/store

  view:
    <<: *service
    image: bridgecam-view:0.2.0
    # Web viewer on :9090, reading the rerun gRPC server on :9876 (kept to server_memory_limit).
    command: [view, /etc/bridgecam/site.toml, --connect, tcp/router:7447, --sink, web,
              --web-port, "9090", --grpc-port, "9876"]
    ports:
      - "9090:9090"
      - "9876:9876"

volumes:
  store-data:
  state-data:
