# One virtual environment for everything; every target sets it up first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# Pinned so pip takes a prebuilt wheel: the local CPU build on CPU machines, PyPI's CUDA build on GPU ones.
TORCH_VERSION ?= 2.13.0
PROFILE ?= paper
# Training runs side by side (python -m geo_reproduce --jobs): a count, or auto for the idle cores.
JOBS ?= 1

.PHONY: setup demo test sweep bench reproduce results clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==$(TORCH_VERSION)
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

# The demo's budget: about two minutes on the Xeon without AMX, three on an AMD EPYC (Zen 1). DEMO_STEPS=10000 is the
# task file's own budget (≈ 8 min). --threads auto: the one run may use every idle core (one where another process runs).
DEMO_STEPS ?= 2000

# Its table in artifacts/demo/: geo-build's default (IVF from 100k rows) is not the exact one `make reproduce` builds,
# and is kept apart from the plan's own (artifacts/reproduce-tables/) and from a user's default --out.
demo: setup  ## penalties and a short Geo-IQL run on the embedded ICU-Sepsis dataset
	$(VENV)/bin/geo-build --dataset icu-sepsis-v2 --out artifacts/demo/icu-sepsis-v2-k10-a0.3.parquet
	$(VENV)/bin/geo-train --penalties artifacts/demo/icu-sepsis-v2-k10-a0.3.parquet --seeds 0,1,2 --steps $(DEMO_STEPS) --eval-every 1000 --threads auto

test: setup
	$(PY) -m pytest -q

sweep: setup  ## the bad-input and fault sweep (tests/bad_inputs.py): every CLI case in a fresh process, ≈ 15 min
	$(PY) -m pytest -q -m sweep --sweep tests/test_sweep.py

bench: setup
	$(PY) bench/bench_build.py
	$(PY) bench/bench_train.py

reproduce: setup
	$(PY) -m geo_reproduce --profile $(PROFILE) --jobs $(JOBS)

results: setup  ## README.md's results block from the committed runs (tests/test_readme.py checks it is current)
	$(PY) -m geo_reproduce.report --readme README.md

clean:
	rm -rf $(VENV) artifacts/*
