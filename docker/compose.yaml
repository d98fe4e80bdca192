# docker compose -f docker/compose.yaml up --build
services:
  trestle:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - trestle-data:/data
    stop_grace_period: 30s
volumes:
  trestle-data:
