# Two user-facing commands: `make run` and `make test` (README). Everything else is plumbing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# The CPU build of torch lies on the build machines' disk; installing it first keeps pip from
# resolving a multi-GB CUDA build for the permissive `torch>=2.3` requirement in pyproject.toml.
TORCH  ?= torch==2.13.0
RUN_OUT ?= runs/latest
# Until the digital twin's dissection tree lands, the main job is the demo tree on fake devices.
RUN_TREE ?= trees/demo.yaml
RUN_ARGS ?= --config config/demo.yaml --autonomy supervised --auto-confirm

.PHONY: run test lint typecheck unit system-deps venv install install-dev clean

run: install
	$(BIN)/surgex run $(RUN_TREE) --out $(RUN_OUT) --overwrite $(RUN_ARGS)

test: install-dev
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/pytest $(PYTEST_ARGS)

lint: install-dev
	$(BIN)/ruff check .

typecheck: install-dev
	$(BIN)/mypy

system-deps:
	@bash scripts/system-deps.sh

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip setuptools wheel

$(VENV)/.torch: | $(BIN)/python
	$(BIN)/pip install -q "$(TORCH)"
	@touch $@

$(VENV)/.installed: pyproject.toml $(VENV)/.torch | system-deps
	$(BIN)/pip install -q -e .
	@touch $@

$(VENV)/.installed-dev: pyproject.toml $(VENV)/.installed
	$(BIN)/pip install -q -e ".[dev]"
	@touch $@

install: system-deps $(VENV)/.installed
install-dev: system-deps $(VENV)/.installed-dev

clean:
	rm -rf $(VENV) build *.egg-info runs
