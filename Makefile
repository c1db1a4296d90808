# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.deps
PKG_STAMP := $(VENV)/.package
SOURCES := setup.py setup.cfg package.xml $(wildcard tiny_decoupling/*.py tiny_decoupling/*/*.py) $(wildcard config/*.yaml)

.PHONY: demo test venv rt-tests clean

venv: $(PKG_STAMP)

$(DEPS_STAMP):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check '.[ros,test]'
	touch $@

# Reinstall the package (not its dependencies) whenever its sources change.
$(PKG_STAMP): $(DEPS_STAMP) $(SOURCES)
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall .
	touch $@

demo: $(PKG_STAMP)
	$(VENV)/bin/sim --params-file config/paper.yaml --duration 20 --out runs/paper

# Two workers, a test file each at a time (its fixtures and processes stay together), each
# in a ROS domain of its own.
test: $(PKG_STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile test

# cyclictest (Debian's rt-tests): the kernel's timer floor that `bench --realtime` measures
# the loop against. Installed with apt where there is apt (as root, or through sudo).
SUDO := $(if $(filter 0,$(shell id -u)),,sudo)
rt-tests:
	@command -v cyclictest >/dev/null || { command -v apt-get >/dev/null \
	  && { $(SUDO) apt-get install -y rt-tests || { $(SUDO) apt-get update \
	  && $(SUDO) apt-get install -y rt-tests; }; }; } \
	  || { echo 'rt-tests: no apt-get here; install rt-tests (cyclictest) by hand'; exit 1; }
	@cyclictest --help 2>&1 | head -1

clean:
	rm -rf $(VENV) build runs *.egg-info
