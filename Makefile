# osil: the two entry points (see README). Both create .venv from environment.lock if absent.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
SCALE ?= small
NOTEBOOKS := $(sort $(wildcard notebooks/[0-9][0-9]_*.ipynb))

.PHONY: figures test venv lock

$(VENV)/.installed: environment.lock pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet -r environment.lock
	$(VENV)/bin/pip install --quiet --no-deps -e .
	@touch $@

venv: $(VENV)/.installed

# Regenerate every figure and table at $(SCALE) (default: small): runs the notebooks in order.
figures: $(VENV)/.installed
	@mkdir -p scratch/executed
	@for nb in $(NOTEBOOKS); do \
		echo "== $$nb (scale=$(SCALE))"; \
		MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/papermill --cwd notebooks "$$nb" \
			"scratch/executed/$$(basename $$nb)" -p scale $(SCALE) || exit 1; \
	done

# The test suite (unit tests, and every notebook at ci scale through papermill).
test: $(VENV)/.installed
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/python -m pytest -q

# Refresh environment.lock from a fresh venv of the unpinned requirements (see README).
lock:
	rm -rf /tmp/osil-lock-venv && $(PYTHON) -m venv /tmp/osil-lock-venv
	/tmp/osil-lock-venv/bin/pip install --quiet torch==2.13.0 -e '.[notebooks,dev]'
	(echo "# Pinned environment for osil (Python 3.11, CPU). Regenerate with: make lock"; \
	 /tmp/osil-lock-venv/bin/pip freeze --exclude-editable | grep -v '^osil') > environment.lock
