# Two commands for a fresh machine: `make demo` and `make test` (`make test-fast` skips the slow tests,
# `make lint` runs ruff).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU torch first, pinned, so no dependency can pull a CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,rl,onnx,ray,bag,minari]'
	# The bench extra (PyFlyt, the speed reference) without its numpy<2 pin: pyproject.toml says why.
	$(BIN)/pip install -q --no-deps pyflyt==0.29.0
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/tio-gym demo

test: $(STAMP)
	$(BIN)/python -m pytest

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/tio-gym bench

clean:
	rm -rf $(VENV) runs
