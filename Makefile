# The README's two commands: `make run` serves, `make test` runs the whole suite.
LISTEN ?= 127.0.0.1:8080
DATA_DIR ?= ./data

.PHONY: run test bootstrap build lint openapi

bootstrap:
	./scripts/bootstrap

build: bootstrap
	cargo build --release --locked

run: build
	./target/release/trestle serve --listen $(LISTEN) --data-dir $(DATA_DIR)

lint: bootstrap
	cargo clippy --locked --all-targets -- -D warnings

test: lint
	cargo test --locked

# Rewrites the committed spec after an API change (the drift test compares against it).
openapi:
	cargo run --locked --quiet -- openapi > openapi/openapi.json
