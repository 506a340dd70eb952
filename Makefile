PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

$(BIN)/stochmpc: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e .
	@touch $@

$(VENV)/.test-extras: $(BIN)/stochmpc
	$(BIN)/pip install --quiet -e '.[test]'
	# ampyc, the reference ifsmpc/rismpc of tests/test_prs.py; without its notebook dependencies (jupyter, pyqt6)
	$(BIN)/pip install --quiet --no-deps 'ampyc==0.0.3'
	@touch $@

demo: $(BIN)/stochmpc
	$(BIN)/stochmpc reproduce --quick --out out/report
	@echo "open out/report/report.html (or out/report/report.md)"

test: $(VENV)/.test-extras
	$(BIN)/ruff check src tests
	$(BIN)/pytest -q -n 2

bench: $(BIN)/stochmpc
	$(BIN)/pip install --quiet -e '.[bench,dask]'
	$(BIN)/stochmpc bench --json out/bench.json

clean:
	rm -rf $(VENV) out build *.egg-info src/*.egg-info
