# `make test` is the project's test command (README, CI).
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# where torch's CPU wheel is found when its index is unreachable (pip's find-links here)
FIND_LINKS ?= $(shell pip config get global.find-links 2>/dev/null)

.PHONY: test serve lint typecheck install install-locked lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/python -m service.proto
	touch $(STAMP)

install: $(STAMP)

# The exact versions and hashes of requirements-dev.lock (the Dockerfile installs the
# runtime part, requirements.lock); `make lock` re-resolves both from pyproject.toml
# (uv, with torch from pip's configured find-links where its index is not reachable).
install-locked: $(BIN)/python
	$(BIN)/pip install --quiet --require-hashes -r requirements-dev.lock
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m service.proto
	touch $(STAMP)

lock: $(BIN)/python
	$(BIN)/pip install --quiet uv
	$(BIN)/uv pip compile pyproject.toml --generate-hashes --python-version 3.11 \
	  $(if $(FIND_LINKS),--find-links $(FIND_LINKS) --no-emit-find-links) \
	  --custom-compile-command "make lock" -o requirements.lock
	$(BIN)/uv pip compile pyproject.toml --extra dev --generate-hashes --python-version 3.11 \
	  $(if $(FIND_LINKS),--find-links $(FIND_LINKS) --no-emit-find-links) \
	  --custom-compile-command "make lock" -o requirements-dev.lock

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy cddm service tools
	$(BIN)/python -m pytest -q

serve: $(STAMP)
	$(BIN)/cddm serve

lint: $(STAMP)
	$(BIN)/ruff check .

typecheck: $(STAMP)
	$(BIN)/mypy cddm service tools

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
