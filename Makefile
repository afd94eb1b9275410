# `make demo` and `make test` bootstrap .venv on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-quick clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/meshreg demo --out demo_out

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench-quick: $(STAMP)
	$(BIN)/meshreg bench --quick --json benchmarks/results/quick.json

bench: $(STAMP)
	$(BIN)/meshreg bench --json benchmarks/results/full.json

clean:
	rm -rf $(VENV) demo_out
