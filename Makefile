# Thin targets over the Python entry points; each creates .venv and installs the project first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SCENARIOS := $(if $(SCENARIO),scenarios/$(SCENARIO).toml,$(wildcard scenarios/*.toml))
# the consensus-error baseline (--controller consensus) is generated for the paper's presets
PAPER := $(filter scenarios/paper_%,$(SCENARIOS))

.PHONY: all codegen sim firmware test bench regen lint clean

all: sim

# (PYTHONWARNINGS: setuptools' notice that an editable install of a flat layout uses a meta
# path finder is printed on every install, and nothing a user of edgeform can act on)
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	PYTHONWARNINGS=ignore $(PY) -m pip install --quiet -e '.[test,firmware]'
	touch $(STAMP)

codegen: $(STAMP)
	$(PY) -m codegen $(SCENARIOS)
	$(if $(PAPER),$(PY) -m codegen $(PAPER) --controller consensus)

sim: codegen
	$(PY) -m sim --skip-infeasible $(SCENARIOS)

# every agent of SCENARIO (default: every scenario) on an emulated Cortex-M4F; installs the
# Arm toolchain and QEMU first when missing and this is root with apt-get
firmware: $(STAMP)
	$(PY) -m sim.firmware $(SCENARIOS)

test: $(STAMP)
	$(VENV)/bin/ruff check codegen sim tests
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench
	$(PY) -m bench.firmware

regen: $(STAMP)
	$(PY) -m codegen $(wildcard scenarios/*.toml)
	$(PY) -m codegen $(wildcard scenarios/paper_*.toml) --controller consensus

lint: $(STAMP)
	$(VENV)/bin/ruff check codegen sim tests bench

clean:
	rm -rf build results .pytest_cache
