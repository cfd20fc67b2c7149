# Every target sets itself up first (venv at .venv, packages, GL libraries).
.PHONY: setup quickstart test test-slow lint bench

setup:
	@bash scripts/setup.sh

quickstart: setup
	.venv/bin/resvla quickstart

test: setup
	.venv/bin/ruff check resvla
	.venv/bin/python -m pytest -q

test-slow: setup
	.venv/bin/python -m pytest -q -m slow

lint: setup
	.venv/bin/ruff check resvla

bench: setup
	.venv/bin/resvla bench
