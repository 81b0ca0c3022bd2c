# syntax=docker/dockerfile:1
#
# The pmg service image: the `pmg` binary (the web studio and its three.js from
# npm built in), the ONNX Runtime shared library (from the PyPI wheel
# `onnxruntime`, as scripts/ort-env.sh does) and one model bundle.
#
#   docker build -t pmg:0.1.0 .                                        # models/bundles/default
#   docker build -t pmg:tiny --build-arg BUNDLE=models/bundles/tiny .  # the tiny test bundle
#   docker run --rm -p 8080:8080 -p 50051:50051 pmg:0.1.0
#
# Needs BuildKit (the default builder of current Docker) for the cache mounts.

ARG RUST_VERSION=1.95
ARG NODE_VERSION=20
ARG DEBIAN_RELEASE=bookworm
ARG PYTHON_VERSION=3.11
# Keep in step with scripts/ort-env.sh. The library must provide the ONNX
# Runtime API version the server's `ort` crate is built for (api-31).
ARG ONNXRUNTIME_VERSION=1.32.0

# --- 0. three.js for the web studio (npm; embedded into the binary) ----------
FROM node:${NODE_VERSION}-${DEBIAN_RELEASE}-slim AS web
WORKDIR /web
COPY server/web/package.json server/web/package-lock.json ./
RUN npm ci --omit=dev --no-audit --no-fund

# --- 1. Build the server -----------------------------------------------------
FROM rust:${RUST_VERSION}-${DEBIAN_RELEASE} AS builder
WORKDIR /src
# protoc comes from the protoc-bin-vendored crate (server/build.rs) and the
# tokenizers crate builds oniguruma with the image's C compiler: nothing else
# to install. No ONNX Runtime at build time either (ort's load-dynamic).
COPY Cargo.toml Cargo.lock ./
COPY proto ./proto
COPY server ./server
# server/build.rs checks it, server/src/api/studio.rs embeds it (the page at GET /)
COPY --from=web /web/node_modules ./server/web/node_modules
# Debug info stays out of the image (the release profile keeps some for perf).
ENV CARGO_PROFILE_RELEASE_STRIP=debuginfo
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/usr/local/cargo/git \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p pmg-server \
 && install -D -m 0755 target/release/pmg /out/pmg

# --- 2. The ONNX Runtime library from the PyPI wheel --------------------------
FROM python:${PYTHON_VERSION}-slim-${DEBIAN_RELEASE} AS ort
ARG ONNXRUNTIME_VERSION
# Only the shared library is wanted: no dependencies, no Python at run time.
RUN pip install --no-cache-dir --no-deps --target /tmp/wheel "onnxruntime==${ONNXRUNTIME_VERSION}" \
 && mkdir -p /out/lib \
 && cp /tmp/wheel/onnxruntime/capi/libonnxruntime.so.* /out/lib/ \
 && test -f "/out/lib/libonnxruntime.so.${ONNXRUNTIME_VERSION}"

# --- 3. Runtime ----------------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim AS runtime
ARG ONNXRUNTIME_VERSION
# Model bundle to bake in (a directory with manifest.json), relative to the
# build context.
ARG BUNDLE=models/bundles/default

# libstdc++6 and libgcc-s1 for ONNX Runtime; curl for the HEALTHCHECK.
# DL3008 (pin apt versions): the Debian release is pinned, and exact package
# versions would break the build at its next point or security release.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends libstdc++6 libgcc-s1 curl \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 pmg \
 && useradd --system --uid 10001 --gid pmg --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin pmg

COPY --from=ort /out/lib/ /opt/pmg/lib/
COPY --from=builder /out/pmg /usr/local/bin/pmg
COPY ${BUNDLE} /opt/pmg/bundle

ENV ORT_DYLIB_PATH=/opt/pmg/lib/libonnxruntime.so.${ONNXRUNTIME_VERSION} \
    PMG_BUNDLE=/opt/pmg/bundle \
    PMG_HOST=0.0.0.0 \
    PMG_PORT=8080 \
    PMG_GRPC_PORT=50051 \
    RUST_LOG=info

# Numeric, so that Kubernetes' runAsNonRoot can check it.
USER 10001:10001
EXPOSE 8080 50051

# Liveness (the process serves HTTP); readiness is GET /readyz.
# DL3025 (JSON form): the shell form is needed so that a changed PMG_PORT is used.
# hadolint ignore=DL3025
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD curl -fsS "http://127.0.0.1:${PMG_PORT:-8080}/healthz" >/dev/null || exit 1

# pmg handles SIGTERM itself: readiness goes false, in-flight requests drain
# (up to PMG_DRAIN_TIMEOUT seconds), then it exits.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/pmg"]
CMD ["serve"]
