# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
export MPLBACKEND ?= Agg

.PHONY: demo test test-slow bench report lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# CPU build of torch first: a plain `torch` requirement could pull a multi-GB CUDA build.
	$(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e ".[control,rl,dev,dist]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/run/run_mpc.py --geometry brick --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) scripts/bench/bench_plant.py --out runs/bench_plant.json

# every figure and table of the speed-accuracy report from cached runs (QUICK=1: a tiny one)
report: $(STAMP)
	$(PY) scripts/report.py $(if $(QUICK),--quick,)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .numba_cache runs
