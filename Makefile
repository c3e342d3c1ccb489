# tagsight — the four commands a developer needs: setup, test, demo, bench.
# Only the machine's python3 and cargo are required; everything else goes into .venv/.

PYTHON ?= python3
VENV   := $(CURDIR)/.venv
PY     := $(VENV)/bin/python
export VIRTUAL_ENV := $(VENV)
export PATH := $(VENV)/bin:$(PATH)

.PHONY: setup build test lint test-rust test-py demo bench clean

setup: $(VENV)/.deps-stamp build

$(VENV)/.deps-stamp: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "maturin>=1.7,<2" "numpy>=1.23" "av>=12" "matplotlib>=3.6" "pillow>=9" \
		"pytest>=7" "hypothesis>=6" "opencv-python-headless>=4.8" "pupil-apriltags>=1.0.4" \
		"pyarrow>=14" "ray>=2.9"
	touch $@

# Builds the Rust extension (release) and installs tagsight into .venv in development mode, for this
# machine's CPU (-C target-cpu=native: POPCNT for the codebook scans, SSE4.1's rounding, AVX2 where the
# compiler vectorises; 8-11% less time per frame here, the same results bit for bit, since Rust never
# fuses or reorders floating-point operations on its own). `make setup PORTABLE=1` builds for any CPU
# of the architecture instead, as `pip install .` and `maturin build` do.
ifeq ($(PORTABLE),)
NATIVE := RUSTFLAGS="$(RUSTFLAGS) -C target-cpu=native"
endif
build: $(VENV)/.deps-stamp
	$(NATIVE) $(VENV)/bin/maturin develop --release -q

test: setup lint test-rust test-py

# The lint gate: one format, no clippy warnings (missing docs on the core's public API are errors).
lint:
	cargo fmt --all --check
	cargo clippy --all-targets --release -q -- -D warnings

test-rust:
	cargo test --release -p tagsight -q

test-py: setup
	$(PY) -m pytest -q tests

demo: setup
	$(PY) -m tagsight demo

# Refreshes the README picture (docs/demo_frame.png) from the demo's run; `make demo` writes only under out/.
.PHONY: docs-picture
docs-picture: setup
	$(PY) -m tagsight demo --docs-frame docs/demo_frame.png

# (numpy's OpenBLAS threads spin between calls and take CPU from whichever detector is being timed.)
bench: setup
	OPENBLAS_NUM_THREADS=1 $(PY) bench/run_all.py

clean:
	rm -rf target out .venv python/tagsight/*.so
