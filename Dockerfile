# syntax=docker/dockerfile:1
#
# boneset: multi-stage build from source, small Debian runtime, non-root, tini as PID 1,
# configured by environment only (BONESET_*; see docs/operating.md).
#
#   docker build -t boneset .
#   docker run -p 8080:8080 -e BONESET_API_KEYS=radiology:<sha256 of the key> boneset
#
# Without BONESET_DATABASE_URL the SQLite store lives in /var/lib/boneset (mount a volume
# there, one replica only); with BONESET_DATABASE_URL=postgres://... the container keeps
# nothing locally and any number of replicas may run.

# The base images, as build arguments only so that a machine without a registry can give
# its own (deploy/image-check.sh makes both from Debian's packages); the defaults are the
# images this is built from. The build stage must keep the runtime's Debian release (glibc).
ARG BUILD_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

# ---- build ------------------------------------------------------------------------------
FROM ${BUILD_IMAGE} AS build
WORKDIR /src
# Only what the binary is built from (.dockerignore keeps target/, tests and .git out).
COPY Cargo.toml Cargo.lock openapi.yaml ./
COPY crates crates
COPY src src
# Release build without debug info: a small image; the stripped binary still logs JSON.
ENV CARGO_PROFILE_RELEASE_DEBUG=0 \
    CARGO_PROFILE_RELEASE_STRIP=symbols \
    CARGO_TERM_COLOR=never
# Cache mounts keep the registry and the target directory between builds (BuildKit);
# --locked builds exactly the dependency versions the tests ran with.
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked --bin boneset \
    && install -m 0755 target/release/boneset /usr/local/bin/boneset

# ---- runtime ----------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime
# tini as PID 1: forwards SIGTERM to boneset (graceful shutdown: stop claiming, flip
# readiness, hand running jobs back) and reaps zombies. No CA bundle is needed: TLS (webhooks,
# PostgreSQL) uses rustls with the roots compiled in.
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini=0.19.0-1+b3 \
    && rm -rf /var/lib/apt/lists/*
# A fixed numeric uid/gid so Kubernetes' runAsNonRoot can check it and volumes can be
# prepared for it.
RUN groupadd --system --gid 10001 boneset \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/boneset --shell /usr/sbin/nologin boneset \
    && install -d -o 10001 -g 10001 -m 0700 /var/lib/boneset
COPY --from=build /usr/local/bin/boneset /usr/local/bin/boneset

# Container defaults: production (API keys required, listens on all interfaces), data in
# the volume path. Everything else has the service's own defaults; override by environment.
ENV BONESET_MODE=production \
    BONESET_LISTEN=0.0.0.0:8080 \
    BONESET_DATA_DIR=/var/lib/boneset
USER 10001:10001
WORKDIR /var/lib/boneset
EXPOSE 8080

# Liveness of the process itself, with bash's /dev/tcp: no curl in the image. The port is
# taken from BONESET_LISTEN so the check follows a changed listen address.
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/${BONESET_LISTEN##*:} && printf 'GET /healthz HTTP/1.0\\r\\nHost: localhost\\r\\n\\r\\n' >&3 && head -n1 <&3 | grep -q ' 200 '"]

STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/boneset"]
CMD ["serve"]
