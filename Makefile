# Every target installs the project into .venv first (re-run only when pyproject.toml changes).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= default
RUN ?=
SECONDS_BUDGET ?=

.PHONY: install test test-all lint bench train eval transfer-test goals urdf clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=python3)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: install
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m ''

lint: install
	$(PY) -m ruff check robot kin_train dyn_test tests benchmarks

bench: install
	$(PY) benchmarks/bench_env.py --out benchmarks/results.json

urdf: install
	$(PY) -m robot.build_urdf

train: install
	$(PY) -m kin_train.train --preset $(PRESET) $(if $(RUN),--run-dir $(RUN),)

eval: install
	$(PY) -m kin_train.evaluate_all $(if $(RUN),--run-dir $(RUN),)

transfer-test: install
	$(PY) -m dyn_test.transfer --goals runs/transfer_goals.npz --generate-goals --out runs/transfer/transfer --episodes 100 $(TRANSFER_ARGS)

clean:
	rm -rf $(VENV)
