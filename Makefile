# panoptes — run `make help` for the list of targets.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV     ?= .venv
PY       := $(VENV)/bin/python
PIP      := $(PY) -m pip
PANOPTES := $(VENV)/bin/panoptes
STAMP    := $(VENV)/.installed
# Every install step uses the one constraints file (torch/torchvision pair, see docs/install.md).
PIPC     := $(PIP) install -c constraints.txt
APT_PKGS := libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri libgl1
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

TASK  ?= sweep

.PHONY: help
help: ## Show this help
	@grep -hE '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  \033[36m%-14s\033[0m %s\n", $$1, $$2}'

.PHONY: sysdeps
sysdeps: ## Install the system libraries for headless MuJoCo rendering (apt)
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] && echo "" || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): setup.cfg pyproject.toml constraints.txt hardware_drivers/setup.cfg
	$(MAKE) sysdeps
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIPC) --upgrade pip
	$(PIPC) torch==2.14.1 torchvision==0.29.1
	$(PIPC) -e '.[sim,dev,interop,viz,matrix,gym,serve]'
	$(PIPC) -e hardware_drivers
	touch $@

.PHONY: install
install: $(STAMP) ## Create .venv and install panoptes, its extras and the hardware drivers

.PHONY: test
test: $(STAMP) ## Install everything (first run) and run the test suite
	$(PY) -m pytest -q

.PHONY: test-slow
test-slow: $(STAMP) ## Run the slow tests too
	$(PY) -m pytest -q -m "not gpu and not hardware"

.PHONY: lint
lint: $(STAMP) ## ruff lint and format check
	$(VENV)/bin/ruff check src tests hardware_drivers plugins
	$(VENV)/bin/ruff format --check src tests hardware_drivers plugins

.PHONY: browser-deps
browser-deps: ## Install Debian's headless Chromium (apt) for the report page's browser test and make demo's check
	@dpkg -s chromium >/dev/null 2>&1 || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] && echo "" || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; }

.PHONY: test-browser
test-browser: $(STAMP) browser-deps ## Open the HTML report in headless Chromium: screenshot, table, videos
	$(PY) -m pytest -q -m browser

.PHONY: demo
demo: $(STAMP) ## The main job: collect sim demos, train the cpu experiment, evaluate, report
	$(PY) -m panoptes.lab.demo

.PHONY: ablations
ablations: $(STAMP) ## The paper's variants x 3 seeds, trained + evaluated (Ray; RAY_ADDRESS= a cluster), then the report
	$(PY) -m panoptes.lab.ablations --task $(TASK) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(SIM_TASK),--sim-task $(SIM_TASK)) \
	  $(if $(STEPS),--steps $(STEPS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(ENGINE),--engine $(ENGINE)) \
	  $(if $(PARALLEL),--parallel $(PARALLEL)) $(if $(MLFLOW_URI),--mlflow-uri $(MLFLOW_URI)) $(ABLATION_ARGS)
	$(PANOPTES) report $(if $(MLFLOW_URI),--mlflow-uri $(MLFLOW_URI)) --html outputs/report/report.html

.PHONY: interop-check
# The LeRobot our export targets (LeRobotDataset v3.0), which needs Python >= 3.12. uv (from PyPI) makes
# its venv with LEROBOT_PYTHON: a version (uv uses a matching python on the PATH, or downloads a build of
# it) or the path of an interpreter. Where only package registries are reachable, uv cannot download
# one: give LEROBOT_PYTHON=/path/to/python3.12 (or 3.13).
LEROBOT_VERSION ?= 0.6.1
LEROBOT_PYTHON  ?= 3.12
LEROBOT_VENV    ?= .venv-lerobot
UV              := $(VENV)/bin/uv
interop-check: $(STAMP) ## LeRobot 0.6.1's own library loads our export and its datasets import (own venv)
	test -x $(UV) || $(PIPC) uv
	$(LEROBOT_VENV)/bin/python -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null || \
	  { rm -rf $(LEROBOT_VENV) && $(UV) venv -q --python $(LEROBOT_PYTHON) $(LEROBOT_VENV); }
	$(UV) pip install --python $(LEROBOT_VENV)/bin/python -q "lerobot==$(LEROBOT_VERSION)"
	$(LEROBOT_VENV)/bin/python -c "import importlib.metadata as m, sys; v = m.version('lerobot'); \
	  sys.exit(0 if v == '$(LEROBOT_VERSION)' else f'lerobot {v} in $(LEROBOT_VENV), not $(LEROBOT_VERSION)')"
	MUJOCO_GL=$(MUJOCO_GL) bash tests/interop/lerobot_check.sh $(PY) $(LEROBOT_VENV)/bin/python

.PHONY: bench
bench: $(STAMP) ## Print the benchmark figures (JSON lines)
	$(PANOPTES) bench all --threads $(or $(THREADS),1)

.PHONY: results
results: $(STAMP) ## Write docs/results.md from the result records (docs/results/*.jsonl; bench --record appends)
	$(PANOPTES) bench report

.PHONY: mlflow-ui
mlflow-ui: $(STAMP) ## Open the MLflow UI on http://127.0.0.1:5000 for ./mlflow.db
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///mlflow.db --host 127.0.0.1 --port 5000

.PHONY: clean
clean: ## Remove generated runs, data and caches (keeps .venv)
	rm -rf runs outputs data mlflow.db mlartifacts .pytest_cache
