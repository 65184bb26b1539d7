# Two commands matter: `make demo` (the main job) and `make test` (what CI runs).
VENV ?= .venv
PY := $(VENV)/bin/python
export PYTHONUNBUFFERED := 1

.PHONY: setup test lint format demo bench bench-gpu clean

setup:
	bash scripts/setup.sh

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

# pytest exits 5 when no test ran: that is a failure here.
test: lint
	$(PY) -m pytest tests $(PYTEST_ARGS)

demo: setup
	$(PY) scripts/demo.py $(DEMO_ARGS)

bench: setup
	$(PY) bench/run_all.py $(BENCH_ARGS)

bench-gpu: setup
	$(PY) bench/run_all.py --device cuda $(BENCH_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
