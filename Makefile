# Two user-facing commands: `make run` and `make test` (README). Everything else is plumbing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# The CPU build of torch lies on the build machines' disk; installing it first keeps pip from
# resolving a multi-GB CUDA build for the permissive `torch>=2.3` requirement in pyproject.toml.
TORCH  ?= torch==2.13.0
RUN_OUT ?= runs/latest
# The main job: the cholecystectomy dissection in the digital twin, with the builtin perception
# (the project's own networks, no ground truth), supervised with the checkpoint auto-confirmed.
# `surgex run` exits 0 only when the dissection succeeds; `make run` reports how it ended and
# where its audit log and metrics are, and fails only when the run could not be made at all
# (exit status 2 and up, or no summary written: bad arguments, a crash). On seed 30 the
# builtin run separates the gallbladder in 3 passes (eighteenth session, the `fossa` twin:
# 199.7 s of twin time, 17.6 s of energy, 3.1 mm² collateral; about 11 min of wall time
# beside another twin run, 27 min with the install; docs/status.md); some seeds still fail
# (9 of 10 held-out seeds separated), and the report says so.
RUN_TREE ?= trees/cholecystectomy_dissection.yaml
RUN_SEED ?= 30
RUN_PERCEPTION ?= builtin
RUN_ARGS ?= --config config/run.yaml --seed $(RUN_SEED) --perception $(RUN_PERCEPTION) \
            --autonomy supervised --auto-confirm

# The suite runs on every core (pytest-xdist), a test file to a worker: module and session
# fixtures (twin runs, rendered frames, the firmware build) are made once per worker that needs
# them, not once per test. `make test PYTEST_ARGS=` runs it in one process, as plain `pytest`
# does (and `-s` shows the figures tests print).
PYTEST_ARGS ?= -n auto --dist loadfile

.PHONY: run test lint typecheck unit system-deps venv install install-dev clean

run: install
	@status=0; $(BIN)/surgex run $(RUN_TREE) --out $(RUN_OUT) --overwrite $(RUN_ARGS) || status=$$?; \
	echo "make run: surgex exited $$status (0: the dissection succeeded; 1: it ended failed, faulted or aborted)"; \
	echo "make run: audit log $(RUN_OUT)/events.jsonl, metrics $(RUN_OUT)/metrics.json, summary $(RUN_OUT)/summary.json"; \
	test $$status -le 1 && test -f $(RUN_OUT)/summary.json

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
