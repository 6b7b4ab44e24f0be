# tasa-data: every target builds its own virtual environment (.venv) when it is missing or stale.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Free space a new .venv needs (torch's CUDA build alone is about 4 GB; the whole venv about 6.3 GB).
MIN_FREE_GB ?= 7
export HF_HUB_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: venv test test-fast lint typecheck format demo paper bench fuzz crash-trials soak clean

venv: $(STAMP)

$(STAMP): pyproject.toml tools/find-python.sh tools/check-disk.sh
	@set -eo pipefail; \
	if [ ! -x $(PY) ] || ! $(PY) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then \
	  base=$$(tools/find-python.sh) || exit 1; \
	  tools/check-disk.sh . $(MIN_FREE_GB) || exit 1; \
	  echo "creating $(VENV) with $$base"; \
	  rm -rf $(VENV); "$$base" -m venv $(VENV); \
	fi; \
	$(PY) -m pip install -q --upgrade pip 2>&1 | { grep -v 'is ignored: it is neither' || true; }; \
	echo "installing tasa-data and its dependencies (first time: torch arrives with lerobot, a few GB)"; \
	PIP_NO_CACHE_DIR=1 $(PY) -m pip install -q -e '.[dev]' 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }; \
	$(PY) -c 'import tasa_data, lerobot' || { echo "install incomplete: see the pip output above"; exit 1; }; \
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not e2e"

lint: $(STAMP)
	$(VENV)/bin/ruff check tasa_data tests benchmarks reliability
	$(VENV)/bin/ruff format --check tasa_data tests benchmarks reliability

typecheck: $(STAMP)
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff check --fix tasa_data tests benchmarks reliability
	$(VENV)/bin/ruff format tasa_data tests benchmarks reliability

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info

bench: $(STAMP)
	$(PY) benchmarks/run_all.py $(BENCH) $(if $(BENCH_ARGS),-- $(BENCH_ARGS))

# The recording path (tasa-record --rig sim), then the paper's protocol at its "demo" size (<= 15 min, 2 cores).
demo: $(STAMP)
	$(PY) -m tasa_data.demo $(DEMO_ARGS)

# The paper's whole evaluation protocol (docs/evaluation.md, "Reproduce the paper"); resumes in PAPER_OUT.
PAPER_OUT ?= paper-out
paper: $(STAMP)
	$(VENV)/bin/tasa-eval reproduce --out=$(PAPER_OUT) $(PAPER_ARGS)

fuzz: $(STAMP)
	$(PY) reliability/fuzz.py $(FUZZ_ARGS)

crash-trials: $(STAMP)
	$(PY) reliability/crash_trials.py $(CRASH_ARGS)

soak: $(STAMP)
	$(PY) reliability/soak.py $(SOAK_ARGS)
