# syntax=docker/dockerfile:1
# Trestle in a container: build with the Rust toolchain, run on slim Debian 12 as a non-root
# user with exactly the shared libraries the binary links.
#   docker build -f docker/Dockerfile -t trestle .     (from the repository root)
# The bases are build arguments: `make image-check` builds on bases made with debootstrap.
ARG BUILD_BASE=rust:1.95-bookworm
ARG RUNTIME_BASE=debian:bookworm-slim

FROM ${BUILD_BASE} AS build
ENV DEBIAN_FRONTEND=noninteractive
RUN apt-get update -qq \
    && apt-get install -y -qq --no-install-recommends ca-certificates gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# Debian's OpenCV and the ONNX Runtime library from its PyPI wheel: a layer of its own, kept
# until the bootstrap script changes.
COPY scripts/bootstrap scripts/bootstrap
RUN ./scripts/bootstrap && rm -rf /var/lib/apt/lists/*
COPY Cargo.toml Cargo.lock ./
COPY crates crates
COPY migrations migrations
COPY src src
# Downloaded crates and compiled dependencies stay in cache mounts between builds, so a change
# to Trestle's sources recompiles Trestle alone.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p trestle --bin trestle \
    && cp target/release/trestle /usr/local/bin/trestle
# The Debian packages that hold the libraries the binary and ONNX Runtime link (their own
# dependencies follow with apt): the runtime stage installs these and nothing else.
RUN for lib in $(ldd /usr/local/bin/trestle .deps/onnxruntime/libonnxruntime.so.* \
        | awk '$2 == "=>" && $3 ~ /^\// {print $3}' | sort -u); do \
        dpkg -S "$lib" 2>/dev/null || dpkg -S "$(readlink -f "$lib")"; \
    done | cut -d: -f1 | sort -u > /runtime-packages \
    && cat /runtime-packages

FROM ${RUNTIME_BASE}
ENV DEBIAN_FRONTEND=noninteractive
COPY --from=build /runtime-packages /tmp/runtime-packages
RUN apt-get update -qq \
    && xargs -a /tmp/runtime-packages apt-get install -y -qq --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* /tmp/runtime-packages \
    && useradd --system --uid 10001 --user-group --home-dir /app --no-create-home trestle \
    && mkdir -p /data && chown trestle:trestle /data
WORKDIR /app
COPY --from=build /usr/local/bin/trestle /usr/local/bin/trestle
COPY --from=build /src/.deps/onnxruntime /app/.deps/onnxruntime
COPY models /app/models
ENV TRESTLE_LISTEN=0.0.0.0:8080 \
    TRESTLE_DATA_DIR=/data \
    TRESTLE_MODELS__DIR=/app/models \
    TRESTLE_MODELS__ONNXRUNTIME=/app/.deps/onnxruntime/libonnxruntime.so.1.31.1
USER trestle
VOLUME /data
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s CMD ["trestle", "healthcheck"]
ENTRYPOINT ["trestle", "serve"]
