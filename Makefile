# curbside: set-up, tests and the demo. Every target does its own set-up on a fresh machine.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
APT_STAMP := $(VENV)/.apt-installed
APT_PACKAGES := libosmesa6 mesa-vulkan-drivers iproute2
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: setup test test-extended demo lint format bench clean

setup: $(STAMP) $(APT_STAMP)

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Reinstalls only when the dependency files change; pip skips what is already there.
$(STAMP): $(VENV)/bin/python requirements.txt constraints.txt pyproject.toml
	$(VENV)/bin/pip install -q -r requirements.txt -c constraints.txt
	$(VENV)/bin/pip install -q --no-deps --no-build-isolation -e .
	touch $@

# System libraries: OSMesa for headless MuJoCo rendering, iproute2 for network namespaces.
$(APT_STAMP): $(VENV)/bin/python
	@if dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then echo "apt packages present"; \
	else apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(APT_PACKAGES); fi
	touch $@

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

test-extended: setup
	CURBSIDE_EXTENDED=1 $(PY) -m pytest -q

demo: setup
	$(VENV)/bin/curbside demo

lint:
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

clean:
	rm -rf $(VENV) build *.egg-info
