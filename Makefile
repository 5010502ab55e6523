# The README's first two commands: `make demo` and `make test`.
# Both create .venv and install the project into it on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,scale]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sitl-mock demo

# On every core (pytest-xdist; the real-SITL tests take turns: tests/conftest.py).
test: $(STAMP)
	$(BIN)/python -m pytest --numprocesses auto --maxprocesses 4

bench: $(STAMP)
	$(BIN)/python -m sitl_mock.lab.bench

clean:
	rm -rf $(VENV) build *.egg-info
