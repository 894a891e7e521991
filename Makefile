# Developer shortcuts; the README's two commands are the supported set-up.
PY ?= python

.PHONY: test lint format demo bench
test:
	$(PY) -m pytest -q
lint:
	ruff check . && ruff format --check .
format:
	ruff format . && ruff check --fix .
demo:
	memvln-edge run --max-steps 20
bench:
	$(PY) -m tools.bench_runtime
