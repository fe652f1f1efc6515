# Canopy server plus a client that replays the bundled VLP-16 recording into it.
#
#     cd deploy && docker compose up --build
#
# Paths are relative to this file: the build context is the repository root (..).

name: canopy

x-image: &image
  image: canopy:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile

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

volumes:
  canopy-data:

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
