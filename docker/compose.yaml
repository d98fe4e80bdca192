# Trestle across machines, on one machine: PostgreSQL for the rows, an S3-compatible bucket
# (MinIO) for the photos, one API process and two worker processes that share nothing on disk.
#
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml logs api | grep 'admin API key'   # printed once
#
# The API answers on 127.0.0.1:8080; scale the workers with `--scale worker=N`. Change the
# passwords below before this leaves a test machine (docs/operations.md, "Many machines").
# One container on its own folder and SQLite instead: `docker run -p 8080:8080 -v
# trestle-data:/data trestle` (docs/operations.md, "In a container").

x-trestle: &trestle
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: trestle
  environment: &trestle-env
    TRESTLE_STORE__URL: postgres://trestle:trestle-db-password@postgres:5432/trestle
    TRESTLE_BLOBS__URL: s3://trestle/photos?endpoint=http://minio:9000&region=us-east-1
    AWS_ACCESS_KEY_ID: trestle
    AWS_SECRET_ACCESS_KEY: trestle-bucket-password
    AWS_REGION: us-east-1
  depends_on:
    postgres:
      condition: service_healthy
    bucket:
      condition: service_completed_successfully
  stop_grace_period: 30s

services:
  postgres:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: trestle
      POSTGRES_PASSWORD: trestle-db-password
      POSTGRES_DB: trestle
      POSTGRES_INITDB_ARGS: --locale=C.UTF-8
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "trestle", "-d", "trestle"]
      interval: 2s
      timeout: 5s
      retries: 30

  minio:
    image: minio/minio
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: trestle
      MINIO_ROOT_PASSWORD: trestle-bucket-password
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 5s
      retries: 30

  # Makes the bucket (with versioning, for backups), then exits.
  bucket:
    image: minio/mc
    depends_on:
      minio:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set store http://minio:9000 trestle trestle-bucket-password &&
        mc mb --ignore-existing store/trestle &&
        mc version enable store/trestle

  api:
    <<: *trestle
    command: ["--workers", "0"]
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - api-data:/data

  worker:
    <<: *trestle
    entrypoint: ["trestle", "worker"]
    command: ["--listen", "0.0.0.0:9091", "--workers", "1"]
    environment:
      <<: *trestle-env
      TRESTLE_LISTEN: 0.0.0.0:9091
    healthcheck:
      test: ["CMD", "trestle", "healthcheck", "--addr", "127.0.0.1:9091"]
      interval: 30s
      timeout: 10s
      start_period: 60s
    deploy:
      replicas: 2
    # Each worker keeps its own photo cache and spools in its container's /data.

volumes:
  postgres-data:
  minio-data:
  api-data:
