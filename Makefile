# The two set-up commands: `make run` and `make test`. Both create .venv when it is missing.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.lap-installed
EXTRAS ?= sim,hf,dev

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export RAY_USAGE_STATS_ENABLED ?= 0
export TOKENIZERS_PARALLELISM ?= false
# stage commands (`python -m pipelines.<stage>`) and tools run from the project environment
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)

.PHONY: run test test-all bench install lint clean mlflow ray-up ray-down

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel

# Reinstall only when the dependency list changes.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -e '.[$(EXTRAS)]'
	touch $(STAMP)

install: $(STAMP)

## run: the main job on the embedded default: `dvc repro` of every stage in dvc.yaml
##      PROFILE=NAME runs a profile of params.yaml as a DVC experiment (`lap config profile` lists them)
##      and copies its metric files, dvc.lock, params.yaml and report (report.md, figures) to results/NAME/
run: install
	$(VENV)/bin/lap config check --quiet $(if $(PROFILE),--profile $(PROFILE)) params.yaml
	@start=$$(date +%s); \
	$(if $(PROFILE),$(VENV)/bin/dvc exp run $$($(VENV)/bin/lap config profile $(PROFILE)),$(VENV)/bin/dvc repro); \
	status=$$?; echo "pipeline: $$(( ($$(date +%s) - start) / 60 )) min $$(( ($$(date +%s) - start) % 60 )) s (each stage's time: the report, Where the time went)"; \
	exit $$status
	@$(if $(PROFILE),rm -rf results/$(PROFILE) && mkdir -p results/$(PROFILE) && git rev-parse HEAD > results/$(PROFILE)/commit && \
	    for f in dvc.lock params.yaml outputs/evaluate/metrics.json outputs/pretrain/metrics outputs/finetune/metrics outputs/vlm_pretrain/metrics \
	        outputs/report/report.md outputs/report/figures outputs/report/manifest.json; do \
	        if [ -e $$f ]; then cp -r --parents $$f results/$(PROFILE)/; fi; done && \
	    echo "metric files: $(CURDIR)/results/$(PROFILE)/ (the profile's dvc.lock, params.yaml, metrics and report; commit them)")
	@awk -F'|' '/^## Comparison of methods/{f=1;next} /^## /{f=0} f && /^\|/{t=1; print "|"$$2"|"$$4"|"$$5"|"$$7"|"$$8"|"$$13"|"; next} f && t{f=0}' \
	    outputs/report/report.md
	@echo "report:  $(CURDIR)/outputs/report/report.html (and report.md)"
	@echo "MLflow:  sqlite:///$(CURDIR)/mlflow/mlflow.db; browse it with 'make mlflow' (http://127.0.0.1:5000)"

## test: the fast suite (everything not marked slow)
test: install
	$(PY) -m pytest

## test-all: also the tests marked slow
test-all: install
	$(PY) -m pytest -m ""

## bench: every benchmark under benchmarks/
bench: install
	@set -e; for f in benchmarks/*.py; do echo "== $$f"; $(PY) $$f; done

## mlflow: the tracking server + UI on the local SQLite store (MLFLOW_PORT, default 5000)
mlflow: install
	$(VENV)/bin/lap mlflow $(if $(MLFLOW_PORT),--port $(MLFLOW_PORT))

## ray-up / ray-down: a local Ray head with the dashboard on 127.0.0.1:8265, for `ray job submit`
ray-up: install
	$(VENV)/bin/lap ray start $(if $(RAY_NUM_CPUS),--num-cpus $(RAY_NUM_CPUS))

ray-down: install
	$(VENV)/bin/lap ray stop

## lint: ruff, and the import contracts of pyproject.toml (the layers of docs/architecture.md)
lint: install
	$(VENV)/bin/ruff check lap pipelines tests benchmarks
	$(VENV)/bin/ruff format --check lap pipelines tests benchmarks
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
