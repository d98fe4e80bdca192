# Trestle in a container: build in the Rust image, run on slim Debian 12.
# Build from the repository root: docker build -f docker/Dockerfile -t trestle .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN ./scripts/bootstrap && cargo build --release --locked -p trestle --bin trestle

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY --from=build /src/target/release/trestle /usr/local/bin/trestle
COPY --from=build /src/.deps/onnxruntime /app/.deps/onnxruntime
COPY --from=build /src/models /app/models
ENV TRESTLE_LISTEN=0.0.0.0:8080 TRESTLE_DATA_DIR=/data
VOLUME /data
EXPOSE 8080
HEALTHCHECK CMD ["/bin/sh", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q 200 <&3"]
ENTRYPOINT ["trestle", "serve"]
