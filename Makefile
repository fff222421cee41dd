# `make demo` and `make test` each create or refresh .venv themselves.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench bench-quick lint docs clean system-deps

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --progress-bar on -e ".[dev,notebooks,gl,mesh,docs]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/diffshade demo --out out

# The headless Mesa (llvmpipe) OpenGL stack that the conformance tests compare against.
system-deps:
	bash scripts/install-gl.sh

# A test whose worker process dies (a native crash, not a failed assertion) is run once more in a
# fresh worker and reported as "rerun"; a failed assertion is never rerun.
test: $(STAMP) system-deps
	MPLBACKEND=Agg $(PY) -m pytest -n 2 --nbmake --durations=20 \
	  --reruns 1 --only-rerun "crashed while running" --max-suite-reruns 2 tests notebooks

# The API reference and the notebooks as a static site in site/.
docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict

# Each benchmark times diffshade and its peers in the same run and prints ratios. `bench` runs
# every row of docs/benchmarks.md (about 15 minutes; logs in results/benchmarks/), `bench-quick`
# a smaller version of each.
bench: $(STAMP)
	bash benchmarks/table.sh $(PY)

bench-quick: $(STAMP)
	$(PY) benchmarks/bench_shading.py
	$(PY) benchmarks/bench_render.py --quick
	$(PY) benchmarks/bench_contours.py --quick
	$(PY) benchmarks/bench_isosurface.py --quick
	$(PY) benchmarks/bench_fit.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests experiments benchmarks

clean:
	rm -rf $(VENV) out site .pytest_cache
