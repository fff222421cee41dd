# `make demo` and `make test` each create or refresh .venv themselves.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench lint clean system-deps

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,notebooks,gl,mesh]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) experiments/demo.py --out out

# The headless Mesa (llvmpipe) OpenGL stack that the conformance tests compare against.
system-deps:
	bash scripts/install-gl.sh

test: $(STAMP) system-deps
	$(PY) -m pytest -n 2 --nbmake tests notebooks

# Each benchmark times diffshade and its peers in the same run and prints ratios.
bench: $(STAMP)
	$(PY) benchmarks/bench_shading.py
	$(PY) benchmarks/bench_render.py --quick
	$(PY) benchmarks/bench_contours.py --quick
	$(PY) benchmarks/bench_isosurface.py --quick
	$(PY) benchmarks/bench_fit.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests experiments benchmarks

clean:
	rm -rf $(VENV) out .pytest_cache
