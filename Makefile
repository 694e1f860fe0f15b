# Two commands on a fresh Linux machine (Python >= 3.11):
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run the test suite
VENV   ?= .venv
PYTHON ?= python3
PY      = $(VENV)/bin/python
# The CPU build of torch; a GPU host installs its CUDA build into the venv first (see README).
TORCH  ?= torch==2.13.0

.PHONY: venv demo test bench clean

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e '.[test,viz]'
	touch $@

demo: venv
	$(VENV)/bin/lago demo

test: venv
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/pytest -q

bench: venv
	$(VENV)/bin/lago bench transport

clean:
	rm -rf $(VENV) runs .pytest_cache
