# Every target creates .venv on first use; `make demo` and `make test` are the
# README's quick start, `.ci/run` calls `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS := test,continuous,minari,dask,bench,dev,peers,jit
# d3rlpy pins gymnasium==1.0.0 (no Taxi-v4): installed without its dependencies, which the
# `peers` extra lists (factored_reco/baselines/peers.py)
D3RLPY := d3rlpy==2.8.1

.PHONY: demo test test-slow test-all lint format bench docs clean venv

# the modules of factored_reco/recovery/_jit.py's KERNEL_MODULES: their content keys the kernels' cache
KERNELS := factored_reco/recovery/_jit.py factored_reco/recovery/_lanes.py \
	factored_reco/recovery/_kernel.py factored_reco/recovery/_bfs_kernel.py \
	factored_reco/experiments/_rollout_kernel.py factored_reco/baselines/_fbrl_kernel.py
KSTAMP := $(VENV)/.kernels-stamp

venv: $(KSTAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[$(EXTRAS)]'
	$(PY) -m pip install --quiet --no-deps $(D3RLPY)
	touch $(STAMP)

# compile the numba kernels once, into their content-keyed cache (factored_reco/recovery/_jit.py),
# again whenever a kernel module changes: no run pays the compilation
$(KSTAMP): $(STAMP) $(KERNELS)
	$(PY) -m factored_reco.recovery._jit
	touch $(KSTAMP)

demo: $(KSTAMP)
	$(VENV)/bin/factored-reco demo

test: $(KSTAMP)
	$(PY) -m pytest -q

test-slow: $(KSTAMP)
	$(PY) -m pytest -q -m slow

test-all: $(KSTAMP)
	$(PY) -m pytest -q -m 'slow or not slow'

lint: $(KSTAMP)
	$(VENV)/bin/ruff check factored_reco tests benchmarks
	$(VENV)/bin/ruff format --check factored_reco tests benchmarks

format: $(KSTAMP)
	$(VENV)/bin/ruff format factored_reco tests benchmarks
	$(VENV)/bin/ruff check --fix factored_reco tests benchmarks

# BENCH_SIZES=1e6,1e7 runs a subset of bench_kernel.py (see its docstring)
bench: $(KSTAMP)
	$(PY) benchmarks/bench_kernel.py
	$(PY) benchmarks/bench_recovery.py
	$(PY) benchmarks/bench_act.py
	$(PY) benchmarks/bench_taxi.py > benchmarks/results_taxi.txt; rc=$$?; cat benchmarks/results_taxi.txt; exit $$rc

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache results
