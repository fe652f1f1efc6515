# syntax=docker/dockerfile:1
#
# Canopy server image: `canopy-server` (entrypoint) and the `canopy` CLI.
#
# The build context is the repository root:
#
#     docker build -f deploy/Dockerfile -t canopy .
#
# BuildKit (the default builder since Docker 23) reads deploy/Dockerfile.dockerignore, which
# keeps target/ (gigabytes) and .git/ out of the context. Without BuildKit the whole folder is
# sent; the COPY lines below take only the workspace's sources either way.

ARG RUST_VERSION=1
ARG DEBIAN_SUITE=bookworm

# --- builder ----------------------------------------------------------------------------
FROM rust:${RUST_VERSION}-${DEBIAN_SUITE} AS builder
WORKDIR /src

# Every workspace member must be present for `--locked` (tests/ is a member; server/
# declares benches/ and embeds the path of server/data).
COPY Cargo.toml Cargo.lock ./
COPY proto proto
COPY client client
COPY server server
COPY tests tests

# The registry and target/ live in cache mounts, so a rebuild after a source change
# recompiles only the workspace crates; the binaries are copied out of the cache in the
# same step, stripped (the release profile keeps line tables for profiling: about 100 MB
# unstripped). The protobuf code is generated with protox (pure Rust): no protoc needed.
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked \
        -p canopy-server --bin canopy-server \
        -p canopy-client --bin canopy \
 && install -D -s -m 0755 -t /out target/release/canopy-server target/release/canopy

# --- runtime ----------------------------------------------------------------------------
FROM debian:${DEBIAN_SUITE}-slim AS runtime

# A fixed, numeric non-root user, so that Kubernetes' runAsNonRoot/fsGroup and host bind
# mounts (chown 10001:10001) can match it.
ARG CANOPY_UID=10001
ARG CANOPY_GID=10001
RUN groupadd --system --gid "${CANOPY_GID}" canopy \
 && useradd --system --uid "${CANOPY_UID}" --gid canopy \
        --home-dir /var/lib/canopy --no-create-home --shell /usr/sbin/nologin canopy \
 && install -d -o canopy -g canopy -m 0750 /var/lib/canopy

COPY --from=builder /out/canopy-server /out/canopy /usr/local/bin/

# Snapshots (snapshot-*.ot) and the write-ahead log (wal-*.log). A new named volume takes
# this directory's owner (canopy), so the server can write to it.
VOLUME ["/var/lib/canopy"]
EXPOSE 50051
ENV RUST_LOG=info

USER ${CANOPY_UID}:${CANOPY_GID}

# canopy-server handles SIGTERM itself: it stops accepting connections, lets open streams
# finish for --grace (10 s), then syncs the log (or writes a last snapshot with
# `--durability snapshot`). Give it more than that: `docker stop -t 60`.
STOPSIGNAL SIGTERM

# Uses MapService.Info (served with auth once --auth-token-file is set: then add
# `--token-file FILE`, and with TLS an https:// URL and `--ca-cert FILE`). Kubernetes
# ignores HEALTHCHECK and uses its own probes (see k8s/).
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["canopy", "--server", "http://127.0.0.1:50051", "info"]

# Further `serve` flags go after the image name (`docker run ... canopy --resolution 0.05`)
# or in compose's `command:`. --listen and --data-dir are set here and may not be repeated.
ENTRYPOINT ["canopy-server", "serve", "--listen", "0.0.0.0:50051", "--data-dir", "/var/lib/canopy"]
CMD []
