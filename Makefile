# The two commands a new user needs: `make demo` and `make test`. Both set up first.
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_DIR ?= data/synthetic
DEMO_OUT ?= data/releases

.PHONY: setup demo test lint bench clean serve

setup:
	@scripts/setup

demo: setup
	@scripts/demo "$(DEMO_DIR)" "$(DEMO_OUT)"

test: setup
	@scripts/test

lint: setup
	$(VENV)/bin/ruff check agloc flows tasks tests
	$(VENV)/bin/mypy agloc flows tasks tests

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf data/synthetic data/releases .pytest_cache
