# `make demo` and `make test` create or refresh .venv/ and then run; nothing else is installed by hand.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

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

clean:
	rm -rf out .pytest_cache
