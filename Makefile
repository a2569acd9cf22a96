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

# The main job, the paper's two-stage pipeline: stage 1 trains the image stage (backbone + FPN + Faster R-CNN, its 2D
# losses alone first, then jointly with mono queries), stage 2 the 3D stage with temporal stereo on it, frozen with its
# detector (smv2d/config/presets.py); the evaluation on the detector's proposals prints mAP / NDS, the 2D metrics and
# the stereo diagnostics; the same checkpoint on oracle proposals (projected GT boxes) is the diagnostic upper bound.
DEMO := work_dirs/synth-cpu-stereo
demo: setup
	$(BIN)/smv2d train synth-cpu-image --resume
	$(BIN)/smv2d train synth-cpu-stereo --resume
	$(BIN)/smv2d eval --checkpoint $(DEMO)/latest.pth --report
	$(BIN)/smv2d eval --checkpoint $(DEMO)/latest.pth --set model.detector=oracle --out $(DEMO)/eval_synth_val_oracle
	$(BIN)/python scripts/proposals_report.py --learned $(DEMO)/eval_synth_val --oracle $(DEMO)/eval_synth_val_oracle \
		--report-dir $(DEMO) --out learned_vs_oracle

test: setup
	$(BIN)/python -m pytest -q

# ruff (lint + format check, configured in pyproject.toml); CI runs it before the tests
lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info
