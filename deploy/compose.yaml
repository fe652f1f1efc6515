# Canopy server plus a client that replays the bundled VLP-16 recording into it.
#
#     cd deploy && docker compose up --build
#
# The profile `cluster` adds a replicated map: a 3-node NATS JetStream cluster (nats-1..3,
# one volume each) and three Canopy replicas fed by its log (replica-1..3, host ports
# 50061-50063, no volume: the log and the snapshots live in JetStream), plus
# `replay-cluster`, which streams the recording through the replicas with failover:
#
#     cd deploy && docker compose --profile cluster up --build
#
# Paths are relative to this file: the build context is the repository root (..).

name: canopy

x-image: &image
  image: canopy:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile

# One NATS node of the cluster: JetStream on, stored in its volume, routes to the others.
# Port 4222 clients, 6222 routes, 8222 monitoring (health).
x-nats: &nats
  image: nats:2.15.1-alpine
  profiles: [cluster]
  restart: unless-stopped
  healthcheck:
    # Healthy once its JetStream is up and current with the cluster.
    test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8222/healthz"]
    interval: 5s
    timeout: 3s
    retries: 3
    start_period: 30s

# The NATS flags every node shares (its name and store come after).
x-nats-cluster: &nats-cluster
  - --jetstream
  - --http_port
  - "8222"
  - --cluster_name
  - canopy
  - --cluster
  - nats://0.0.0.0:6222
  - --routes
  - nats://nats-1:6222,nats://nats-2:6222,nats://nats-3:6222

# One Canopy replica: consumes the map's JetStream stream, takes frames and queries. It
# keeps nothing on disk (the image's /var/lib/canopy volume stays unused).
x-replica: &replica
  <<: *image
  profiles: [cluster]
  entrypoint:
    - canopy-server
    - serve
    - --listen
    - 0.0.0.0:50051
    - --nats
    - nats://nats-1:4222,nats://nats-2:4222,nats://nats-3:4222
    - --map
    - default
    # The map's stream and snapshot bucket are stored on all three NATS nodes.
    - --nats-replicas
    - "3"
  # Sensor model and other `serve` flags go here (the same on every replica), e.g.
  # command: ["--resolution", "0.1"]
  environment:
    RUST_LOG: info
  depends_on:
    nats-1:
      condition: service_healthy
    nats-2:
      condition: service_healthy
    nats-3:
      condition: service_healthy
  # Nothing to sync at a stop (the log is in JetStream): --grace (10 s) for open streams.
  stop_grace_period: 30s
  restart: unless-stopped
  # The image's HEALTHCHECK (`canopy info` on 127.0.0.1:50051) applies; a new replica
  # answers once it has loaded the newest snapshot and caught up with the stream.

services:
  server:
    <<: *image
    # Extra `serve` flags, appended to the image's entrypoint
    # (canopy-server serve --listen 0.0.0.0:50051 --data-dir /var/lib/canopy):
    # command: ["--resolution", "0.1", "--durability", "wal", "--snapshot-every-frames", "1000"]
    #
    # With a token and TLS (flags being added; see the secrets at the end):
    # command: ["--auth-token-file", "/run/secrets/canopy_token",
    #           "--tls-cert", "/run/secrets/canopy_tls_cert", "--tls-key", "/run/secrets/canopy_tls_key"]
    # secrets: [canopy_token, canopy_tls_cert, canopy_tls_key]
    ports:
      - "50051:50051"
    volumes:
      - canopy-data:/var/lib/canopy
    environment:
      RUST_LOG: info
    # Longer than --grace (10 s) plus the final log sync or snapshot; Docker's default of
    # 10 s would kill the server in the middle of it.
    stop_grace_period: 60s
    restart: unless-stopped
    healthcheck:
      # `canopy info` calls MapService.Info. With --auth-token-file add
      # "--token-file", "/run/secrets/canopy_token"; with TLS use https://localhost:50051
      # and "--ca-cert", "/run/secrets/canopy_ca" (the certificate must name localhost, and
      # `server` for the replay client).
      test: ["CMD", "canopy", "--server", "http://127.0.0.1:50051", "info"]
      interval: 10s
      timeout: 5s
      retries: 3
      # Recovery replays the write-ahead log before the server answers: allow for it.
      start_period: 120s

  replay:
    <<: *image
    depends_on:
      server:
        condition: service_healthy
    entrypoint: ["canopy"]
    # One VLP-16 rotation in the KITTI layout (velodyne/ + poses.txt); the same folder also
    # holds it as scans.graph. With a token: add "--token-file", "/run/secrets/canopy_token"
    # (and `secrets: [canopy_token]`); with TLS: https:// and "--ca-cert", FILE.
    command: ["--server", "http://server:50051", "ingest", "/data/velodyne_vlp16", "--rate", "10"]
    volumes:
      - ../server/data:/data:ro
    restart: "no"
    # The image's HEALTHCHECK probes a local server, which this container does not run.
    healthcheck:
      disable: true

  nats-1:
    <<: *nats
    entrypoint: ["nats-server", "--name", "nats-1", "--store_dir", "/data"]
    command: *nats-cluster
    volumes:
      - nats-1-data:/data

  nats-2:
    <<: *nats
    entrypoint: ["nats-server", "--name", "nats-2", "--store_dir", "/data"]
    command: *nats-cluster
    volumes:
      - nats-2-data:/data

  nats-3:
    <<: *nats
    entrypoint: ["nats-server", "--name", "nats-3", "--store_dir", "/data"]
    command: *nats-cluster
    volumes:
      - nats-3-data:/data

  replica-1:
    <<: *replica
    ports:
      - "50061:50051"

  replica-2:
    <<: *replica
    ports:
      - "50062:50051"

  replica-3:
    <<: *replica
    ports:
      - "50063:50051"

  # The recording through the replicas: the client connects to the first that answers and
  # fails over to the next (resending the frames not yet acknowledged).
  replay-cluster:
    <<: *image
    profiles: [cluster]
    depends_on:
      replica-1:
        condition: service_healthy
      replica-2:
        condition: service_healthy
      replica-3:
        condition: service_healthy
    entrypoint: ["canopy"]
    command: ["--server", "http://replica-1:50051,http://replica-2:50051,http://replica-3:50051",
              "ingest", "/data/velodyne_vlp16", "--rate", "10"]
    volumes:
      - ../server/data:/data:ro
    restart: "no"
    healthcheck:
      disable: true

volumes:
  canopy-data:
  nats-1-data:
  nats-2-data:
  nats-3-data:

# File secrets are bind-mounted at /run/secrets/NAME with the host file's owner and mode:
# they must be readable by uid 10001 (the image's canopy user).
# secrets:
#   canopy_token:
#     file: ./secrets/token
#   canopy_tls_cert:
#     file: ./secrets/server.crt
#   canopy_tls_key:
#     file: ./secrets/server.key
#   canopy_ca:
#     file: ./secrets/ca.crt
