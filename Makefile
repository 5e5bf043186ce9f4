# compass: `make help` lists the targets. Everything runs inside .venv, which sees the
# machine's own packages (a torch already installed is used, not downloaded again).

VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.compass-installed
RUST_SRC := $(shell find rust -name '*.rs') Cargo.toml Cargo.lock pyproject.toml

.DEFAULT_GOAL := help

.PHONY: help
help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "} {printf "  %-14s %s\n", $$1, $$2}'

$(PY):
	python3 -m venv --system-site-packages $(VENV)

$(STAMP): $(PY) $(RUST_SRC)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

.PHONY: setup
setup: $(STAMP) ## Create .venv and install compass with its native loader (release build) and dev tools

.PHONY: build
build: $(PY) ## Rebuild the native extension after a Rust change (release, in place)
	$(PY) -m pip install --quiet --no-deps -e .
	@touch $(STAMP)

.PHONY: test
test: setup ## Run all tests: Rust unit tests, then pytest
	cargo test --quiet
	$(PY) -m pytest -q

.PHONY: lint
lint: setup ## rustfmt, clippy (with and without the python feature), ruff, mypy, stubs, the PyO3 boundary, the layers
	cargo fmt --check
	cargo clippy --quiet --all-targets -- -D warnings
	cargo clippy --quiet --all-targets --features python -- -D warnings
	$(PY) -m ruff check python tests benches
	$(PY) -m mypy python/compass
	$(PY) -m mypy.stubtest compass._loader
	@if grep -rl 'pyo3' rust/src | grep -v '^rust/src/python/'; then echo "pyo3 used outside rust/src/python"; exit 1; fi
	$(PY) -m pytest -q -p no:cacheprovider tests/test_layers.py

.PHONY: fmt
fmt: ## Format the Rust code
	cargo fmt

.PHONY: bench
bench: setup ## Criterion benches (cargo bench) and the loader-vs-DataLoader benchmark
	cargo bench --bench loader
	$(PY) benches/loader_vs_torch.py --rounds 5 --frames 120

.PHONY: pretrain
pretrain: setup ## Pretrain COMPASS on the built-in world (CPU-sized; generated once; a few minutes)
	$(PY) -m compass.pretrain --out runs/pretrain

.PHONY: bench-loader
bench-loader: setup ## The loader against a torch DataLoader (about three minutes; prints RESULT ...)
	$(PY) benches/loader_vs_torch.py --rounds 5 --frames 120

.PHONY: bench-synth
bench-synth: setup ## The built-in world's render speed (frames/s, the default set's time and size)
	$(PY) benches/synth_speed.py

.PHONY: bench-train-step
bench-train-step: setup ## The default pretraining step on the CPU (synthetic batch) and the paper-scale step's FLOPs
	$(PY) benches/train_step.py --rounds 2
	$(PY) benches/step_flops.py

.PHONY: bench-loader-photos
bench-loader-photos: setup ## The loader against a DataLoader on camera PNGs ($$COMPASS_TARTANAIR_REAL/image_left), with the prepared cache
	@test -d "$$COMPASS_TARTANAIR_REAL/image_left" || { echo "set COMPASS_TARTANAIR_REAL to a folder with image_left/*.png (640x480 camera frames)"; exit 2; }
	$(PY) benches/loader_vs_torch.py --rounds 5 --frames 120 --photos "$$COMPASS_TARTANAIR_REAL/image_left"

.PHONY: bench-step
bench-step: setup ## The pretraining, racing and VO steps at 1 and 2 threads against the CPU's matmul rates (BASELINE=REF to compare)
	$(PY) benches/step_speed.py --rounds 3 $(if $(BASELINE),--baseline $(BASELINE))

.PHONY: bench-flow
bench-flow: setup ## Flow derived from depth and poses against reading the flow files (clips/s, CPU, disk)
	$(PY) benches/derived_flow.py

.PHONY: bench-decode
bench-decode: setup ## Decoding one PNG / .npy file through the native loader
	$(PY) benches/decode_speed.py --files 40 --passes 5

.PHONY: all
all: lint test ## Lint and test (what CI runs)

.PHONY: clean
clean: ## Remove build outputs and the benchmark data
	cargo clean
	rm -rf $(VENV) bench-data
