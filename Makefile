# Thin targets over the Python entry points; each creates .venv and installs the project first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# SCENARIO= a preset's name (scenarios/<name>.toml) or a path to a .toml file
SCENARIOS := $(if $(SCENARIO),$(if $(filter %.toml,$(SCENARIO)),$(SCENARIO),scenarios/$(SCENARIO).toml),$(wildcard scenarios/*.toml))
# the consensus-error baseline (--controller consensus) is generated for the paper's presets
PAPER := $(filter scenarios/paper_%,$(SCENARIOS))
# every command defaults to generated/, results/ and build/ in the working folder; the targets
# name the checkout's own explicitly (generated/ stays the sim's default: given explicitly it
# would have to hold every run's controller, see docs/commands.md)
GEN := $(CURDIR)/generated
RESULTS := $(CURDIR)/results
BUILD := $(CURDIR)/build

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
	$(PY) -m codegen $(SCENARIOS) --out $(GEN)
	$(if $(PAPER),$(PY) -m codegen $(PAPER) --controller consensus --out $(GEN))

sim: codegen
	$(PY) -m sim --skip-infeasible $(SCENARIOS) --out $(RESULTS) --build $(BUILD)

# every agent of SCENARIO (default: every scenario) on an emulated Cortex-M4F; installs the
# Arm toolchain and QEMU first when missing and this is root with apt-get
firmware: $(STAMP)
	$(PY) -m sim.firmware $(SCENARIOS) --out $(RESULTS) --build $(BUILD)

# one pytest worker per core (pytest-xdist), a test file kept on one worker so that its
# module fixtures are built once
test: $(STAMP)
	$(VENV)/bin/ruff check codegen sim tests
	$(PY) -m pytest -q -n auto --dist loadfile

bench: $(STAMP)
	$(PY) -m bench
	$(PY) -m bench.firmware

regen: $(STAMP)
	$(PY) -m codegen $(wildcard scenarios/*.toml) --out $(GEN)
	$(PY) -m codegen $(wildcard scenarios/paper_*.toml) --controller consensus --out $(GEN)

lint: $(STAMP)
	$(VENV)/bin/ruff check codegen sim tests bench

clean:
	rm -rf build results .pytest_cache
