# Two entry points (README Quickstart): `make demo` and `make test`. Both set up .venv from the pinned
# pyproject.toml first (once), with the ray extra so that the suite runs the evaluation engine's Ray backend
# (about 20 s more to install).
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q --no-cache-dir -e '.[train,test,ray]'
	touch $(STAMP)

.PHONY: setup demo test
setup: $(STAMP)

demo: $(STAMP)
	SDL_VIDEODRIVER=offscreen $(VENV)/bin/python -m examples.drive_autopilot --route Town01-train-00 --traffic busy

test: $(STAMP)
	$(VENV)/bin/ruff check .
	SDL_VIDEODRIVER=offscreen $(VENV)/bin/python -m pytest -q
