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
	$(PIPC) -e '.[sim,dev,interop,viz,matrix,serve]'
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
	$(PY) -m panoptes.demo

.PHONY: ablations
ablations: $(STAMP) ## The paper's variants x 3 seeds, trained + evaluated (Ray; RAY_ADDRESS= a cluster), then the report
	$(PY) -m panoptes.ablations --task $(TASK) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(SIM_TASK),--sim-task $(SIM_TASK)) \
	  $(if $(STEPS),--steps $(STEPS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(ENGINE),--engine $(ENGINE)) \
	  $(if $(PARALLEL),--parallel $(PARALLEL)) $(if $(MLFLOW_URI),--mlflow-uri $(MLFLOW_URI)) $(ABLATION_ARGS)
	$(PANOPTES) report $(if $(MLFLOW_URI),--mlflow-uri $(MLFLOW_URI)) --html outputs/report/report.html

.PHONY: interop-check
LEROBOT_VENV ?= .venv-lerobot
interop-check: $(STAMP) ## LeRobot's own library loads our export and its datasets import (own venv; downloads lerobot)
	test -x $(LEROBOT_VENV)/bin/python || python3 -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q lerobot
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
