# Every target installs the project into .venv first (re-run only when pyproject.toml changes).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= default
RUN ?=
# ROBOT: a name in robot/configs/ (humanoid27, poppy_humanoid, unitree_g1) or a config path.
ROBOT ?= humanoid27
# The folder that holds the public robot descriptions the configs name as $ROBOT_DESCRIPTIONS
# (default: the checkout beside this project, if there is one).
ROBOT_DESCRIPTIONS ?= $(abspath ../shared/robots)
export ROBOT_DESCRIPTIONS
# per-robot file names: the project's own robot keeps the plain ones
SUFFIX := $(if $(filter humanoid27,$(ROBOT)),,_$(notdir $(basename $(ROBOT))))
# the ahead-of-time compiled steps of one environment, of the shipped policy's actor for one
# observation and of both as one policy step (kin_train.aot; about three minutes); without them
# single queries run eagerly
AOT = $(PY) -m kin_train.aot || echo "kin_train.aot: no package built; single queries run eagerly"

.PHONY: install aot test test-all lint bench train eval transfer-test check-robot urdf clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=python3)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(AOT)
	touch $(STAMP)

# (re)build it after a change of the code: a package is kept only for the code it was built from
aot: install
	$(AOT)

test: install
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m ''

lint: install
	$(PY) -m ruff check robot kin_train dyn_test tests benchmarks

bench: install
	$(PY) benchmarks/bench_env.py --robot $(ROBOT) --out benchmarks/results$(SUFFIX).json

urdf: install
	$(PY) -m robot.build_urdf

check-robot: install
	$(PY) -m robot.check $(ROBOT)

train: install
	$(PY) -m kin_train.train --preset $(PRESET) --robot $(ROBOT) $(if $(RUN),--run-dir $(RUN),)

eval: install
	$(PY) -m kin_train.evaluate_all --robot $(ROBOT) $(if $(RUN),--run-dir $(RUN),)

transfer-test: install
	$(PY) -m dyn_test.transfer --robot $(ROBOT) --goals runs/transfer_goals$(SUFFIX).npz --generate-goals --out runs/transfer$(SUFFIX)/transfer --episodes 100 $(TRANSFER_ARGS)

clean:
	rm -rf $(VENV)
