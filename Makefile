# `make demo` and `make test` create or refresh .venv/ and then run; nothing else is installed by hand.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

TRAIN_STAMP := $(VENV)/.installed-train
TRAIN := $(PY) -m isosr_addon.training

.PHONY: setup demo test bench train train-fast extension clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

# The main job on the shipped sample volume: fast network vs bilinear vs reference, animation (scripts/demo.py).
demo: $(TRAIN_STAMP)
	$(PY) scripts/demo.py

# Tests need the training extra too: ONNX-vs-PyTorch parity and the torch twins of the pipeline's functions.
test: $(TRAIN_STAMP)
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

# Per-platform extension zips in dist/ (wheels for cp311 + cp313 on linux-x64, windows-x64, macos-arm64), built and
# validated with Blender's own blender_ext.py, each checked to hold its platform's wheels.
extension: $(STAMP)
	$(PY) scripts/extension.py dist

clean:
	rm -rf out .pytest_cache
