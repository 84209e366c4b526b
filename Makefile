# Deep4D for Blender: environment, demo, tests and the extension zips.
#   make demo       the main job: synthetic capture -> .blend with the character -> Cycles frame in out/demo/
#   make test       the whole test suite, headless, with Blender as a Python module (bpy)
#   make test-fast  the suite without the tests marked slow (trainings, renders, fresh Blender processes)
#   make extension  dist/deep4d-<version>-<platform>.zip, one per platform, built by Blender's own builder
# Each target first makes .venv (Python 3.11) from requirements-dev.txt if it is missing or out of date.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deep4d-installed
# Blender's extension builder, shipped inside the bpy wheel.
BLENDER_EXT = $(shell $(PY) -c "import sysconfig, pathlib; print(next(pathlib.Path(sysconfig.get_paths()['purelib'], 'bpy').glob('*/scripts/addons_core/bl_pkg/cli/blender_ext.py')))")

.PHONY: demo test test-fast extension wheels venv clean

venv: $(STAMP)

# A .venv that is a link (a git worktree sharing another checkout's environment) is used as it is: nothing is
# installed into it from here (a worktree's fresh requirements-dev.txt is always newer than the stamp).
$(STAMP): requirements-dev.txt
	@if [ -L $(VENV) ]; then \
	  echo "$(VENV) links to a shared environment: not installing into it (make venv where it points)"; \
	else \
	  $(PYTHON) -c "import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 'Python 3.11 is needed (bpy 5.0 is built for it); set PYTHON=/path/to/python3.11')" && \
	  { test -x $(PY) || $(PYTHON) -m venv $(VENV); } && \
	  echo "$(PY) -m pip install -r requirements-dev.txt" && \
	  $(PY) -m pip install --quiet --upgrade pip && \
	  $(PY) -m pip install --quiet -r requirements-dev.txt && \
	  touch $(STAMP); \
	fi

wheels: $(STAMP)
	$(PY) tools/fetch_wheels.py

demo: $(STAMP)
	$(PY) scripts/demo.py

test: $(STAMP) wheels
	$(PY) -m pytest

test-fast: $(STAMP) wheels
	$(PY) -m pytest -m "not slow"

extension: $(STAMP) wheels
	$(PY) $(BLENDER_EXT) validate .
	@mkdir -p dist
	$(PY) $(BLENDER_EXT) build --source-dir . --output-dir dist --split-platforms
	@ls -l dist/*.zip

clean:
	rm -rf dist out .pytest_cache
