# Everyday entry points. `make run` and `make test` set everything up on first use.
PY := .venv/bin/python
ARGS ?= --level II

.PHONY: setup run test test-fast lint bench clean

setup:
	@bash scripts/bootstrap.sh

run: setup
	$(PY) -m knows_drake.run $(ARGS)

test: setup
	$(PY) -m pytest -n 2 --durations=15

test-fast: setup
	$(PY) -m pytest -n 2 -m "not slow"

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

bench: setup
	$(PY) benchmarks/qp_latency.py

clean:
	rm -rf .venv .pytest_cache .hypothesis
