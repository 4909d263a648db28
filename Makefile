# `make demo` and `make test` create or refresh .venv/ and then run; nothing else is installed by hand.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

TRAIN_STAMP := $(VENV)/.installed-train
TRAIN := $(PY) -m isosr_addon.training

.PHONY: setup demo test bench train train-fast clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) -m isosr_addon gbuffer demo_data/vtk_nut.vdb --iso 135.44 --size 480x270 \
		--frames 8 --ssaa 2 --preview --overwrite --out out/demo
	@echo "demo: EXR passes and PNG previews in out/demo/"

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) scripts/bench_raycast.py

$(TRAIN_STAMP): $(STAMP) requirements-train.txt
	$(PY) -m pip install --quiet -r requirements-train.txt
	touch $(TRAIN_STAMP)

# Reproduces the shipped models from scratch: dataset (cached under ~/.cache/isosr, resumable), both networks
# (checkpointed, resumable), ONNX export with the parity check, evaluation, figures and model cards in models/.
train: train-fast
	$(TRAIN) train --arch quality
	$(TRAIN) export quality
	$(TRAIN) evaluate

# The fast network alone (under 2 hours on 2 cores, dataset included).
train-fast: $(TRAIN_STAMP)
	$(TRAIN) dataset
	$(TRAIN) train --arch fast
	$(TRAIN) export fast
	$(TRAIN) evaluate --networks fast

clean:
	rm -rf out .pytest_cache
