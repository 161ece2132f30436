# The README's two commands: `make train` and `make test`. Both create .venv if it is missing.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= config/sparse_lunar_lander.yaml
ARGS   ?=

# LOCALHOST discovery is the project's default everywhere; a user's own setting wins.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: install train test lint bench clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[ros,test,view]'
	@touch $(STAMP)

install: $(STAMP)

train: $(STAMP)
	$(VENV)/bin/ppod launch $(CONFIG) $(ARGS)

# lint (ruff), format check, types (mypy on the core and the algorithm), then the tests
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(PY) -m pytest $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[bench]'

clean:
	rm -rf $(VENV) runs .pytest_cache
