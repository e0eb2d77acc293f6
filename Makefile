# wbmpc: the two commands of the README.
#   make demo   set up .venv, run the stack (supervised, loopback, realtime) on scenarios/demo.yaml
#   make test   set up .venv, run the whole test suite (in two passes, see test:)
PYTHON ?= python3
VENV   := .venv
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml native/pyproject.toml native/CMakeLists.txt native/src/riccati_admm.cpp native/src/site_distances.cpp
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "wbmpc needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	@dpkg -s libeigen3-dev >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq libeigen3-dev)
	$(VENV)/bin/python -m pip install --quiet ./native
	$(VENV)/bin/wbmpc build
	$(VENV)/bin/wbmpc build --collision full --cbf
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/wbmpc run scenarios/demo.yaml --mode realtime --transport zenoh

# the in-process tests on 2 workers, then the ones that start
# processes or stacks one at a time (real-time stacks need the machine to themselves)
test: $(STAMP)
	@rc=0; \
	$(VENV)/bin/python -m pytest -q -n 2 --dist load -m "not alone" || rc=$$?; \
	$(VENV)/bin/python -m pytest -q -m alone || rc=$$?; \
	exit $$rc

clean:
	rm -rf $(VENV) runs .pytest_cache
