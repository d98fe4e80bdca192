# The README's two commands: `make run` serves, `make test` runs the whole suite.
LISTEN ?= 127.0.0.1:8080
DATA_DIR ?= ./data

.PHONY: run test bootstrap build lint openapi demo image-check

bootstrap:
	./scripts/bootstrap

build: bootstrap
	cargo build --release --locked

run: build
	./target/release/trestle serve --listen $(LISTEN) --data-dir $(DATA_DIR)

lint:
	./scripts/bootstrap --test
	cargo clippy --locked --workspace --all-targets -- -D warnings

# Every test binary runs (--no-fail-fast), so one failure does not hide the rest: the unit
# tests, tests/integration (one binary), then tests/slow (crash and load, whose tests hold one
# lock, so they run one at a time and alone: cargo runs test binaries one after another). The
# load suite checks
# behaviour under load (no request fails), not speed, so it runs in the debug build with the
# rest: the dependencies are optimised there too, and a release build of everything would
# double the suite's compile time.
# Then the API (with the queue's), a crash and the matching tests once more with the rows in
# PostgreSQL (a throwaway cluster per test binary; see docs/testing.md); the processes on
# PostgreSQL and a bucket are tests/integration/postgres.rs, in the run above.
PG_TESTS := api:: matching:: failpoints::a_crash_before_a_task_commits_reruns_it_once
test: lint
	cargo test --locked --workspace --no-fail-fast
	TEST_STORE=postgres cargo test --locked --test integration --no-fail-fast -- $(PG_TESTS)

# A small simulated survey through the service on ./data; then `make run` and open /ui/.
demo: build
	./target/release/trestle-lab demo --data-dir $(DATA_DIR)

# Rewrites the committed spec after an API change (the drift test compares against it).
openapi:
	cargo run --locked --quiet -- openapi > openapi/openapi.json

# Builds docker/Dockerfile with podman on bases made with debootstrap, starts the image with
# chroot and checks it (libraries, user, health check, /healthz, /readyz). Slow; on demand.
image-check:
	./scripts/image-check
