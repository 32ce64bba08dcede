# gnnreg -- every target sets itself up: it creates .venv if missing and installs the project.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
BASELINES_STAMP := $(VENV)/.installed-baselines
PROFILE ?= cpu
DEMO_DIR ?= runs/demo
DEMO_DATA ?= data/phantoms
DEMO_CASES ?= 24
DEMO_BASELINE ?= none
# compile jobs for the NiftyReg build (CMake reads CMAKE_BUILD_PARALLEL_LEVEL)
JOBS ?= $(shell nproc 2>/dev/null || echo 2)
export WANDB_MODE ?= offline
export PYTHONUNBUFFERED := 1

.PHONY: install install-baselines demo test test-slow lint clean model

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (Python 3.11 is required; set PYTHON=...)"; exit 2; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first and pinned: the CPU wheel; an unpinned resolve pulls a multi-GB CUDA build
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $@

install: $(STAMP)

# NiftyReg is source-only on PyPI: cmake 4 needs the policy floor, and pip's cache may hold a
# differently built wheel, so it is bypassed.
# The build lands the reg_* binaries in site-packages/niftyreg/bin/ or (scikit-build >= 1.0) in
# .venv/bin/; the check fails here, naming where it looked, rather than in a later run.
$(BASELINES_STAMP): $(STAMP)
	CMAKE_POLICY_VERSION_MINIMUM=3.5 CMAKE_BUILD_PARALLEL_LEVEL=$(JOBS) \
	  $(BIN)/python -m pip install --quiet --no-cache-dir -e '.[dev,baselines]'
	$(BIN)/python -c "from gnnreg.baselines.niftyreg import find_binaries; print('NiftyReg:', find_binaries()['reg_f3d'])"
	@touch $@

install-baselines: $(BASELINES_STAMP)

# phantoms -> prepare -> train Ours (paper) and Ours (default) -> evaluate with NiftyReg-SSD/-NMI, Affine
# ICP and centre alignment -> tables (runs/demo); DEMO_BASELINE=voxelmorph_bce_ssd adds a learning baseline
demo: $(BASELINES_STAMP)
	$(BIN)/gnnreg demo --profile $(PROFILE) --data $(DEMO_DATA) --cases $(DEMO_CASES) --out $(DEMO_DIR) \
	  --baseline $(DEMO_BASELINE)

# the shipped models (gnnreg/models: checkpoint, card, figures) rebuilt from nothing with the profile
# MODEL_CONFIG at fixed seeds: the default one, and the mask-conditioned one (the with_masks preset
# over the profile) in gnnreg/models/with_masks; each card is written by the command from its own results
MODEL_CONFIG ?= configs/$(PROFILE).yaml
model: $(STAMP)
	$(BIN)/gnnreg model build --config $(MODEL_CONFIG) --work runs/model
	$(BIN)/gnnreg model build --config $(MODEL_CONFIG) --config configs/ablations/with_masks.yaml \
	  --out gnnreg/models/with_masks --name with_masks --work runs/model_with_masks

# the real NiftyReg baseline is built (once, cached in .venv) so that none of its tests is skipped
test: $(BASELINES_STAMP)
	@command -v chromium >/dev/null 2>&1 || (apt-get update && apt-get install -y chromium)
	GNNREG_REQUIRE_NIFTYREG=1 $(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check gnnreg data_modules tests benchmarks

clean:
	rm -rf .cache runs results wandb lightning_logs

# ------------------------------------------------------------------ experiments (Table 3, appendix)
# make ablation-all [PROFILE=cpu|smoke|paper] [SEEDS="0 1"] [ABLATION_SET="ours laplacian ..."]
# Runs land in results/$(PROFILE)/<name>/seed<k>/ (a finished run has a DONE marker and is skipped;
# a killed fit resumes from its last.ckpt), tables in results/$(PROFILE)/tables/. Data: data/phantoms
# (written as `make demo` does when missing; GNNREG_DATA_ROOT moves it). The default set is Table 3's
# rows for every seed, NiftyReg-SSD/NMI, and the seven learning baselines of the appendix tables
# (the cpu profile gives those the first seed only). `make baselines-all` runs only the learning
# baselines; `make ablation-aggregate` rebuilds the tables from the finished runs. What the whole set
# costs is in docs/notes/2026-12-19-table3-ablations.md.
SEEDS ?= 0 1
LEARNING_BASELINES ?= weaklysup_bce weaklysup_dice weaklysup_bce_ssd voxelmorph_bce_ssd voxelmorph_dice \
                      voxelmorph_dice_ssd voxelmorph_dice_ncc
ABLATION_SET ?= ours variable_ref no_normal_features constant_lambda_vox classical_chamfer laplacian \
                no_disp_reg constant_lambda_edge ours_global ours_pose ours_pose_part niftyreg_ssd niftyreg_nmi $(LEARNING_BASELINES)

.PHONY: ablation-all baselines-all ablation-aggregate

# run the experiments $(1), then aggregate even if some failed (the status reports the failure)
run_and_aggregate = $(BIN)/gnnreg experiment all --profile $(PROFILE) --seeds $(SEEDS) --only $(1); \
	  status=$$?; $(BIN)/gnnreg experiment aggregate --profile $(PROFILE) || status=1; exit $$status

ablation-all: $(STAMP) $(BASELINES_STAMP)
	$(call run_and_aggregate,$(ABLATION_SET))

baselines-all: $(STAMP)
	$(call run_and_aggregate,$(LEARNING_BASELINES))

ablation-aggregate: $(STAMP)
	$(BIN)/gnnreg experiment aggregate --profile $(PROFILE)
