# The two commands a new user needs: `make demo` and `make test`. Both set up first.
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_DIR ?= data/synthetic
DEMO_OUT ?= data/releases

.PHONY: setup demo benchmark-city test lint typecheck bench clean serve

setup:
	@scripts/setup

demo: setup
	@scripts/demo "$(DEMO_DIR)" "$(DEMO_OUT)"

# The embedded benchmark: 3 drives through one synthetic city, train/val/test over held-out regions,
# scored with the random and GNSS baselines (README, "The benchmark city").
benchmark-city: setup
	@scripts/benchmark-city

test: setup
	@scripts/test

lint: setup typecheck
	$(VENV)/bin/ruff check agloc flows tasks tests
	$(VENV)/bin/mypy agloc flows tasks tests

# mypy over the library with check_untyped_defs (pyproject.toml): fails on a type error
typecheck: setup
	$(VENV)/bin/mypy agloc

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf data/synthetic data/benchmark-city data/releases .pytest_cache
