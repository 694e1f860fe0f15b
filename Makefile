# Two commands on a fresh Linux machine (Python >= 3.11):
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run the test suite
VENV   ?= .venv
PYTHON ?= python3
PY      = $(VENV)/bin/python
# The CPU build of torch; a GPU host installs its CUDA build into the venv first (see README).
# torch is the one dependency the lock leaves out: which build (CPU or CUDA) is the host's choice.
TORCH  ?= torch==2.13.0
# Every other dependency, direct and transitive, at an exact version; written by `make lock`.
LOCK   ?= requirements.lock
# pip-tools writes the lock; its own version is pinned so a refresh is reproducible too.
PIP_TOOLS ?= pip-tools==7.6.2

.PHONY: venv demo test lint bench lock fresh-check clean

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -r $(LOCK)
	$(PY) -m pip install -q --no-deps -e .
	$(PY) -m pip check
	touch $@

# Refresh the lock from pyproject.toml. Pins already in the lock are kept unless UPGRADE=1.
# Run it where pip finds the CPU build of torch (as `make venv` does), so that torch's CPU
# dependencies, not a CUDA build's, are what gets locked.
lock:
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install -q "$(PIP_TOOLS)"
	.venv-lock/bin/pip-compile --quiet --strip-extras --extra test --extra viz \
		--unsafe-package torch --no-emit-index-url --no-emit-find-links \
		$(if $(UPGRADE),--upgrade) --output-file $(LOCK) pyproject.toml

# What a newcomer meets: clone the committed main into a new folder, then `make test` and
# `make demo` there with a venv of its own (nothing reused from this checkout).
fresh-check:
	bash scripts/fresh_clone_check.sh

demo: venv
	$(VENV)/bin/lago demo

test: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/pytest -q

# the rules and layout in pyproject.toml [tool.ruff]; CI runs it before the tests
# (`ruff format common services lago tests scripts` fixes the layout)
lint: venv
	$(VENV)/bin/ruff check common services lago tests scripts
	$(VENV)/bin/ruff format --check common services lago tests scripts

bench: venv
	$(VENV)/bin/lago bench transport

clean:
	rm -rf $(VENV) .venv-lock runs .pytest_cache
