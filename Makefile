# The README's two commands: `make train` and `make test`. Both create .venv if it is missing.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
CONFIG ?= config/sparse_lunar_lander.yaml
ARGS   ?=

# LOCALHOST discovery is the project's default everywhere; a user's own setting wins.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: install train test bench clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[ros,test]'
	@touch $(STAMP)

install: $(STAMP)

train: $(STAMP)
	$(VENV)/bin/ppod launch $(CONFIG) $(ARGS)

test: $(STAMP)
	$(PY) -m pytest $(ARGS)

bench: $(STAMP)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[bench]'

clean:
	rm -rf $(VENV) runs .pytest_cache
