# safer-lit: every target builds .venv from environment.lock first, if needed.
#   make repro   run every notebook at the default budget (small)
#   make test    run the test suite (notebooks included, at the smoke budget)
# Others: make notebooks | html | lock | bench | bench-all | clean.  BUDGET=smoke|small|paper

SHELL  := /bin/bash
PYTHON ?= python3
BUDGET ?= small
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-from-lock
export MPLBACKEND ?= Agg
# Small matrices: one BLAS thread each. A multi-threaded OpenBLAS spins against
# whatever else runs on a 2-core machine (measured: an E-step solve 0.9 ms -> 9.8 ms).
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: venv peer-venv repro test notebooks html lock bench bench-all clean

$(STAMP): environment.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@echo "installing environment.lock into $(VENV) (first time: a few minutes)"
	@# pip's config on some machines names local mirrors that may be empty; hide that noise.
	@set -o pipefail; $(BIN)/python -m pip install --quiet -r environment.lock 2>&1 | { grep -v "is ignored: it is neither" || true; }
	@set -o pipefail; $(BIN)/python -m pip install --quiet --no-deps -e . 2>&1 | { grep -v "is ignored: it is neither" || true; }
	@touch $(STAMP)

venv: $(STAMP)

repro: venv
	$(BIN)/safer-lit notebooks run --budget $(BUDGET)
	$(BIN)/safer-lit report

# Two pytest workers (pytest-xdist) on the 2-core machine; --dist loadfile keeps each test file
# on one worker (test_notebooks' notebooks share build/smoke/runs and its run lock).
# PYTEST_WORKERS=0 runs the suite in this one process.
PYTEST_WORKERS ?= 2
test: venv
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile

# Write the .ipynb twins next to the py:percent sources (git-ignored).
notebooks: venv
	$(BIN)/jupytext --sync notebooks/[0-9][0-9]_*.py

# HTML pages of the executed notebooks of a budget (run `make repro` first; figures are
# embedded) in build/<budget>/html/, and the student version: the same pages and notebooks
# without the cells tagged `solution` (the `self-check` cells stay), in html-student/ and
# student/. MathJax is copied to build/<budget>/mathjax/: the pages render offline.
html: venv
	$(BIN)/safer-lit notebooks html --budget $(BUDGET)

# Re-resolve environment.lock from pyproject.toml with pip-tools' pip-compile.
lock:
	@test -x .venv-tools/bin/pip-compile || ($(PYTHON) -m venv .venv-tools && .venv-tools/bin/pip install --quiet pip-tools)
	.venv-tools/bin/pip-compile --quiet --strip-extras --extra test --extra cluster --extra html \
	    --no-emit-index-url --no-emit-find-links -o environment.lock pyproject.toml

# The speed peer (FSRL's CVPO) in its own venv; benchmarks use it when present.
PEER_STAMP := .venv-peer/.installed-from-lock
$(PEER_STAMP): benchmarks/peer-requirements.lock
	@test -x .venv-peer/bin/python || $(PYTHON) -m venv .venv-peer
	@set -o pipefail; .venv-peer/bin/python -m pip install --quiet --no-deps -r benchmarks/peer-requirements.lock 2>&1 | { grep -v "is ignored: it is neither" || true; }
	@touch $(PEER_STAMP)

peer-venv: $(PEER_STAMP)

# One table: the update's phases against their FLOP floor and issue 24's targets, PASS/FAIL
# (the FSRL rows need .venv-peer: make peer-venv). bench-all runs every suite in benchmarks/.
bench: venv
	$(BIN)/python benchmarks/bench.py

bench-all: venv
	@# peer_*.py run inside .venv-peer; the suites call them themselves when it exists.
	@for script in benchmarks/[a-z]*.py; do case $$script in */peer_*|*/bitwise.py|*/smoke_diff.py|*/bench.py|*/kernels.py) continue;; esac; \
	    echo "== $$script"; $(BIN)/python $$script || exit 1; done

clean:
	rm -rf build .pytest_cache
