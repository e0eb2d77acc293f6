# wbmpc: the two commands of the README.
#   make demo   set up .venv, run the stack (supervised, loopback, realtime) on scenarios/demo.yaml
#   make test   set up .venv, run the whole test suite
PYTHON ?= python3
VENV   := .venv
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "wbmpc needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	$(VENV)/bin/wbmpc build
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/wbmpc run scenarios/demo.yaml --mode realtime --transport zenoh

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

clean:
	rm -rf $(VENV) runs .pytest_cache
