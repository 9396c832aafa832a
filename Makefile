# osil: the two entry points (see README). Both create .venv from environment.lock if absent.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
SCALE ?= small
NOTEBOOKS := $(sort $(wildcard notebooks/[0-9][0-9]_*.ipynb))

.PHONY: figures test venv lock

# torch's CPU build is on PyTorch's own index (the lock's --extra-index-url line). Few retries: a
# machine that cannot reach one of the indexes (a mirror, no internet) then loses seconds, not
# ~8 s per package, before pip goes on with the others.
PIP_RETRIES ?= 1

$(VENV)/.installed: environment.lock pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --retries $(PIP_RETRIES) -r environment.lock
	$(VENV)/bin/pip install --quiet --no-deps -e .
	@touch $@

venv: $(VENV)/.installed

# Regenerate every figure and table at $(SCALE) (default: small): runs the notebooks in order.
# The executed copies of a run that writes figures/ go to notebooks/executed/ (committed with
# the figures, for readers); a ci run's to scratch/executed/.
EXECUTED ?= $(if $(filter ci,$(SCALE)),scratch/executed,notebooks/executed)
figures: $(VENV)/.installed
	@mkdir -p $(EXECUTED)
	@for nb in $(NOTEBOOKS); do \
		echo "== $$nb (scale=$(SCALE))"; \
		MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/papermill --cwd notebooks "$$nb" \
			"$(EXECUTED)/$$(basename $$nb)" -p scale $(SCALE) || exit 1; \
	done

# The test suite (unit tests, and every notebook at ci scale through papermill).
test: $(VENV)/.installed
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/python -m pytest -q

# Refresh environment.lock: a throwaway venv of the unpinned requirements (pyproject.toml's
# ranges) with torch's CPU build from PyTorch's index, frozen as name==version lines. Needs
# $(PYTHON) (3.11) and access to PyPI and $(TORCH_INDEX) (or mirrors of them pip is set up for).
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH ?= torch==2.13.0+cpu
lock:
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	$(PYTHON) -m venv "$$tmp/venv" && \
	"$$tmp/venv/bin/pip" install --quiet --retries $(PIP_RETRIES) \
		--extra-index-url $(TORCH_INDEX) "$(TORCH)" -e '.[notebooks,cluster,dev]' && \
	{ echo "# Pinned environment for osil (Python 3.11, CPU). Regenerate with: make lock"; \
	  echo "--extra-index-url $(TORCH_INDEX)"; \
	  "$$tmp/venv/bin/pip" list --format=freeze --exclude-editable | grep -Eiv '^(osil|pip|setuptools|wheel)=='; \
	} > environment.lock.tmp && mv environment.lock.tmp environment.lock
