# make demo   - set everything up from nothing and run the main job
# make test   - the test suite (what CI runs)
# make bench  - the benchmark (JSON on stdout)
SHELL := /bin/bash
UV = $(shell scripts/bootstrap.sh)

.PHONY: setup demo test test-slow bench preview

setup:
	@scripts/bootstrap.sh >/dev/null

demo:
	$(UV) run --frozen lvs demo

preview:
	$(UV) run --frozen lvs preview --out docs/preview

test:
	$(UV) run --frozen pytest -q

test-slow:
	$(UV) run --frozen pytest -q -m slow

bench:
	$(UV) run --frozen lvs benchmark
