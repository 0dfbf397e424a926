# Set-up and the entry points. `make run`, `make check` and `make test` create the virtual environment in
# .venv and install the locked dependencies (requirements.lock) the first time, then reuse it.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup run check test lint bench bench-studies koopman docs regime sim2real screenshots clean

LINTED := testbed tests tools benchmarks scripts
# pytest's workers (pytest-xdist): the suite's tests write only under their own temporary folders
WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -n $(WORKERS) --dist loadscope --no-loadscope-reorder

DICTIONARIES := identity lie lie-paper lie-tower dubins poly rbf
BILINEAR := lie lie-paper lie-tower dubins

$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required")'
	@echo "set-up 1/3: a virtual environment in $(VENV)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@echo "set-up 2/3: the $$(grep -c '==' requirements.lock) locked packages of requirements.lock (a minute or two)"
	$(BIN)/python -m pip install --progress-bar off -r requirements.lock
	@echo "set-up 3/3: the testbed package itself (editable)"
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

## run: the main job on the embedded default (MuJoCo Nigel plant, local runner): the paper end to end, as
## a real car's loop sees it (the `paper` realism profile, 5 seeds): the README's Table 2
run: $(STAMP)
	$(BIN)/testbed reproduce --realism paper --seeds 5 --out runs/reproduce

## setup: the virtual environment with the locked dependencies (every other target makes it first)
setup: $(STAMP)

## lint: ruff, and the layering rule (lint-imports: the contracts in pyproject.toml)
lint: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)
	$(BIN)/lint-imports --no-cache

## check: lint, then the fast tier of the tests (all but those marked integration)
check: lint
	$(PYTEST) -m "not integration"

## test: lint, then the whole test suite
test: lint
	$(PYTEST)

bench: $(STAMP)
	$(BIN)/python benchmarks/startup.py
	$(BIN)/python benchmarks/plant_speed.py
	$(BIN)/python benchmarks/campaign_speed.py
	$(BIN)/python benchmarks/rollout_speed.py
	$(BIN)/python benchmarks/edmd_fit.py --max-samples 1e6
	$(BIN)/python benchmarks/mpc_speed.py

## bench-studies: `fidelity` and `reproduce` from scratch and re-run, against their campaigns' physics (~25 min)
bench-studies: $(STAMP)
	$(BIN)/python benchmarks/study_time.py

## koopman: table1 campaign, a model per dictionary, the prediction table and figure (docs/)
koopman: $(STAMP)
	$(BIN)/testbed campaign table1 --out runs/table1
	mkdir -p runs/koopman docs
	for d in $(DICTIONARIES); do $(BIN)/testbed fit runs/table1 --lifting $$d --out runs/koopman/$$d.npz || exit 1; done
	for d in $(BILINEAR); do $(BIN)/testbed fit runs/table1 --lifting $$d --inputs bilinear \
	  --out runs/koopman/$$d+bilinear.npz || exit 1; done
	$(BIN)/testbed evaluate $(foreach d,$(DICTIONARIES),runs/koopman/$(d).npz) \
	  $(foreach d,$(BILINEAR),runs/koopman/$(d)+bilinear.npz) runs/table1 --out runs/koopman
	cp runs/koopman/evaluation.md docs/koopman_evaluation.md
	cp runs/koopman/prediction.png docs/koopman_prediction.png
	cp runs/table1/overview.png docs/table1_overview.png

## sim2real: a planted "real car"'s logs, calibration to them, fidelity before/after (docs/sim-to-real.md)
sim2real: $(STAMP)
	$(BIN)/python scripts/sim_to_real_demo.py --out runs/sim-to-real --docs docs/sim-to-real.md

## screenshots: a quick campaign with recordings, a tracking run and a quick fidelity study, made afresh in
## runs/screens/ (a kept recording would show the layout of the code that wrote it), and a recording of each
## shot in Rerun's web viewer to docs/recording_*.png, each taken once the viewer shows it (needs chromium;
## measured on a shared 2-core machine: 5 to 6.5 min, the runs 1.5 min and each shot 1 to 1.5 min)
SCREENS := runs/screens
SHOT := $(BIN)/python scripts/rrd_screenshot.py
screenshots: $(STAMP)
	rm -rf $(SCREENS)
	$(BIN)/testbed campaign quick --rrd --out $(SCREENS)/campaign
	$(BIN)/testbed track --controller bicycle --reference $(SCREENS)/campaign/data/eight_tau0.8_r0.parquet \
	  --rrd --name eight --out $(SCREENS)/track
	$(BIN)/testbed fidelity --quick --out $(SCREENS)/fidelity
	mkdir -p docs
	$(SHOT) $(SCREENS)/track/eight.rrd docs/recording_tracking.png
	$(SHOT) $(SCREENS)/campaign/rrd/eight_tau0.8_r0.rrd docs/recording_campaign.png
	$(SHOT) $(SCREENS)/fidelity/closed_loop/rrd/eight_tau0.8_r0.rrd docs/recording_fidelity.png

## docs: regenerate every figure and table the README shows (docs/)
docs: koopman run screenshots
	cp runs/reproduce/figure2.png docs/figure2.png
	cp runs/reproduce/table2.md docs/table2.md
	$(BIN)/testbed reproduce --realism paper --seeds 5 --no-tune --out runs/reproduce-untuned
	cp runs/reproduce-untuned/table2.md docs/table2_untuned.md
	$(BIN)/testbed reproduce --no-tune --out runs/reproduce-ideal
	cp runs/reproduce-ideal/table2.md docs/table2_ideal.md
	cp runs/reproduce-ideal/figure2.png docs/figure2_ideal.png
	$(BIN)/testbed reproduce --no-tune --split run --methods koopman-linear,koopman,bicycle,replay --out runs/reproduce-ideal-run
	cp runs/reproduce-ideal-run/table2.md docs/table2_ideal_run.md
	$(BIN)/python scripts/table2_compare.py "ideal, by run"=runs/reproduce-ideal-run \
	  "ideal, by condition"=runs/reproduce-ideal "paper, 5 seeds, tuned"=runs/reproduce > docs/table2_compare.md
	$(BIN)/testbed fidelity --out runs/fidelity
	cp runs/fidelity/fidelity.png docs/fidelity.png
	cp runs/fidelity/fidelity_closed_loop.png docs/fidelity_closed_loop.png
	cp runs/fidelity/fidelity.md docs/fidelity.md
	$(MAKE) regime
	$(MAKE) sim2real

## regime: the regime map of the fast car over speed x mu (testbed regime), copied into docs/
regime: $(STAMP)
	$(BIN)/testbed regime --out runs/regime
	cp runs/regime/regime.md docs/regime.md
	cp runs/regime/regime_*.png docs/

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
