# `make demo` and `make test` create or refresh .venv/ (and make test .venv313/) and then run; nothing else is
# installed by hand.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# The second test matrix: Blender 5.3 (bpy 5.3.1 wheel, Python 3.13, numpy 2) in .venv313/. PYTHON313 is found on
# PATH, under pyenv or the usual prefixes when not given (make test PYTHON313=/path/to/python3.13).
PYTHON313 ?= $(shell sh scripts/find_python.sh 3.13)
VENV313 := .venv313
PY313 := $(VENV313)/bin/python
STAMP313 := $(VENV313)/.installed

TRAIN_STAMP := $(VENV)/.installed-train
TRAIN := $(PY) -m isosr_addon.training

.PHONY: setup demo test bench train train-fast train-ao train-quality extension clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

$(STAMP313): requirements-py313.txt pyproject.toml
	@py="$(PYTHON313)"; if [ -z "$$py" ] || ! "$$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 13))' 2>/dev/null; then \
	  echo "make: the Blender 5.3 tests need Python 3.13 and PYTHON313='$$py' is none (when not given it is searched on PATH, under pyenv and in /usr): install it or run make test PYTHON313=/path/to/python3.13" >&2; exit 1; fi; \
	  test -x $(PY313) || "$$py" -m venv $(VENV313)
	$(PY313) -m pip install --quiet --upgrade pip
	$(PY313) -m pip install --quiet -r requirements-py313.txt
	$(PY313) -m pip install --quiet --no-deps -e .
	touch $(STAMP313)

setup: $(STAMP)

# The main job on the shipped sample volume: fast network vs bilinear vs reference, animation (scripts/demo.py).
demo: $(TRAIN_STAMP)
	$(PY) scripts/demo.py

# Two matrices, both always run, side by side (most of a fresh clone's test time is numba compiling each
# interpreter's kernels, one core each), then one summary line each (pytest's own):
# - Blender 5.0 (.venv: bpy 5.0.1, Python 3.11, numpy 1.26), every test; it needs the training extra too
#   (ONNX-vs-PyTorch parity, the torch twins of the pipeline's functions);
# - Blender 5.3 (.venv313: bpy 5.3.1, Python 3.13, numpy 2), every test but the training ones (-m "not train": torch
#   is Python 3.11 only). Both install the same extension zip, built once into out/test-dist before they start.
# The 5.0 run prints as it goes; the 5.3 run's log is printed when it ends. Each has its own pytest temp folder.
MATRIX = $(1) -c "import importlib.metadata as m, sys; print('Blender %s (bpy wheel), Python %d.%d, numpy %s' % (m.version('bpy'), *sys.version_info[:2], m.version('numpy')))"
test: $(TRAIN_STAMP) $(STAMP313)
	@rm -rf out/test-dist out/test-logs out/test-tmp; mkdir -p out/test-logs out/test-tmp; \
	export ISOSR_TEST_DIST="$(CURDIR)/out/test-dist"; \
	m1=$$($(call MATRIX,$(PY))); m2=$$($(call MATRIX,$(PY313))); \
	$(PY) scripts/extension.py "$$ISOSR_TEST_DIST" > out/test-logs/extension.log 2>&1 || { cat out/test-logs/extension.log; exit 1; }; \
	echo "== $$m2: all tests but the training ones (-m 'not train'), in the background"; \
	$(PY313) -m pytest -q -m "not train" --basetemp=out/test-tmp/py313 tests > out/test-logs/py313.log 2>&1 & pid2=$$!; \
	echo "== $$m1: all tests"; \
	$(PY) -m pytest -q --basetemp=out/test-tmp/py311 tests 2>&1 | tee out/test-logs/py311.log; rc1=$${PIPESTATUS[0]}; \
	wait $$pid2; rc2=$$?; \
	echo "== $$m2: all tests but the training ones (-m 'not train')"; cat out/test-logs/py313.log; \
	summary() { line=$$(grep -E '^=* ?[0-9]+ (passed|failed|errors?|skipped|deselected)|^=* ?no tests ran' $$1 | tail -n 1); \
	  echo "$$2: $${line:-no pytest summary line}$$([ $$3 -eq 0 ] || echo " (pytest exit $$3)")"; }; \
	echo "== test matrices"; summary out/test-logs/py311.log "$$m1" $$rc1; summary out/test-logs/py313.log "$$m2" $$rc2; \
	test $$rc1 -eq 0 -a $$rc2 -eq 0

bench: $(STAMP)
	$(PY) scripts/bench_raycast.py
	$(PY) scripts/bench_e2e.py --out bench/e2e_1080.json --readme README.md
	$(PY) scripts/bench_inprocess.py --out bench/inprocess_1080.json --readme README.md
	$(PY) scripts/ao_floor.py --out bench/ao_floor_1080.json --readme README.md

$(TRAIN_STAMP): $(STAMP) requirements-train.txt
	$(PY) -m pip install --quiet -r requirements-train.txt
	touch $(TRAIN_STAMP)

# Reproduces the shipped model from scratch: dataset (cached under ~/.cache/isosr, resumable), the fast network
# (checkpointed, resumable), ONNX export with the parity check, evaluation, figures and model card in models/.
train: train-fast train-ao

# The quality network (Weiss et al.'s), no longer shipped: below the fast one on colour at 12-16x its time (README,
# "Models"). This puts models/isosr_quality_x4.onnx back, which `--model quality` then runs.
train-quality: $(TRAIN_STAMP)
	$(TRAIN) dataset
	$(TRAIN) train --arch quality
	$(TRAIN) export quality
	$(TRAIN) evaluate --networks fast quality

# The AO network of `render --sr ao --ao-upscale network` (isosr_addon/training/aonet.py; resumable steps).
train-ao: $(TRAIN_STAMP)
	$(TRAIN) ao dataset
	$(TRAIN) ao train --threads 2
	$(TRAIN) ao export

# The fast network alone (under 2 hours on 2 cores, dataset included).
train-fast: $(TRAIN_STAMP)
	$(TRAIN) dataset
	$(TRAIN) train --arch fast
	$(TRAIN) export fast
	$(TRAIN) evaluate --networks fast

# Per-platform extension zips in dist/ (wheels for cp311 + cp313 on linux-x64, windows-x64, macos-arm64), built and
# validated with Blender's own blender_ext.py, each checked to hold its platform's wheels.
extension: $(STAMP)
	$(PY) scripts/extension.py dist --update-manifest

clean:
	rm -rf out .pytest_cache
