# Quick start: `make demo` (fresh machine: venv, install, run the demo) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# DDS stays on loopback, in a domain of its own (tests pick their own per test).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 42
export MUJOCO_GL ?= egl

.PHONY: install demo test lint bench clean

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(VENV)/bin/dnce demo --goals 20

test: install
	$(PY) -m pytest test -q -p no:cacheprovider

lint: install
	$(PY) -m pytest test/test_flake8.py test/test_pep257.py -q

bench: install
	$(VENV)/bin/dnce bench latency

clean:
	rm -rf $(VENV) build install log *.egg-info
