# The README's two commands: `make demo` (set up + run the main job on the embedded default)
# and `make test` (set up + run the tests). Both create .venv on first use. `make lint`: ruff.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

# The main job: stage 1 trains the image stage (mono queries), stage 2 the 3D stage with temporal stereo on it,
# frozen (smv2d/config/presets.py, STEREO_CPU); the evaluation prints mAP / NDS and the stereo diagnostics.
demo: setup
	$(BIN)/smv2d train synth-cpu-image --resume
	$(BIN)/smv2d train synth-cpu-stereo --resume
	$(BIN)/smv2d eval --checkpoint work_dirs/synth-cpu-stereo/latest.pth --report

test: setup
	$(BIN)/python -m pytest -q

# ruff (lint + format check, configured in pyproject.toml); CI runs it before the tests
lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info
