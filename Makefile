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
export WANDB_MODE ?= offline
export PYTHONUNBUFFERED := 1

.PHONY: install install-baselines demo test test-slow lint clean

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
$(BASELINES_STAMP): $(STAMP)
	CMAKE_POLICY_VERSION_MINIMUM=3.5 $(BIN)/python -m pip install --quiet --no-cache-dir -e '.[dev,baselines]'
	@touch $@

install-baselines: $(BASELINES_STAMP)

# phantoms -> prepare -> train Ours and VoxelMorph -> evaluate with NiftyReg-SSD -> tables (runs/demo)
demo: $(BASELINES_STAMP)
	$(BIN)/gnnreg demo --profile $(PROFILE) --data $(DEMO_DATA) --cases $(DEMO_CASES) --out $(DEMO_DIR)

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

lint: $(STAMP)
	$(BIN)/ruff check gnnreg data_modules tests benchmarks

clean:
	rm -rf .cache runs results wandb lightning_logs
