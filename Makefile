# make demo: calibrate the bundled ReelAx8 data and write the report. make test: the whole suite.
# Both create .venv when it is missing and install the project with its test extras.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install demo test docs bench data clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/factorgraph-cal fk data/reelax8/robot.toml data/reelax8/measurements.csv --out reports/demo/poses-nominal.csv
	$(BIN)/factorgraph-cal calibrate data/reelax8/robot.toml data/reelax8/measurements.csv --method odr --no-report --out reports/demo
	$(BIN)/factorgraph-cal check-cables data/reelax8/robot.toml data/reelax8/measurements.csv --out reports/demo
	$(BIN)/factorgraph-cal report reports/demo
	@echo "The calibration report: reports/demo/report.html (and report.md)"

test: install
	$(BIN)/lint-imports
	$(BIN)/ruff check
	$(BIN)/ruff format --check
	$(BIN)/python -m pytest -n auto

# the manual (docs/, mkdocs.yml) as a site in site/
docs: install
	$(BIN)/python -m mkdocs build --strict

# every benchmark (benchmarks/bench_*.py) beside its baseline; rewrites benchmarks/RESULTS.md
bench: install
	$(BIN)/python benchmarks/results.py

# regenerate the bundled dataset (seeded: the same files every time)
data: install
	$(BIN)/factorgraph-cal simulate data/reelax8.toml --out data/reelax8 --configs 44 --validation 10 --outliers 4 --seed 8

clean:
	rm -rf $(VENV) .pytest_cache
