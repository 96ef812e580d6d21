# Two commands on a fresh machine: `make run` and `make test` (see README.md).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export SAM2_BUILD_CUDA ?= 0
export RAC_TEST_POSTGRES_URL ?= postgresql+psycopg://postgres@127.0.0.1:5432/test

.PHONY: run test install migrate bench clean

# -qq: pip says nothing but errors (a fresh install printed about 190 lines of build warnings)
PIP := $(BIN)/pip --disable-pip-version-check

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(PIP) install -qq --upgrade pip

# the robot extra too: tests/rac_core/robot/test_xarm_contract.py checks the xArm backend and its
# stand-in against the real SDK (pure Python, about 200 kB). The Makefile is a prerequisite so that
# a venv made before a change of this line (the robot extra came so) installs again.
$(STAMP): pyproject.toml Makefile | $(BIN)/python
	@echo "installing the project and its dependencies into $(VENV) (a few minutes the first time)"
	$(PIP) install -qq -e '.[test,robot]'
	touch $(STAMP)

install: $(STAMP)

migrate: install
	$(BIN)/rac db upgrade

run: migrate
	$(BIN)/rac serve

# pytest-xdist workers: one per core, at most MAX_JOBS. Each test file runs whole on one worker
# (--dist loadfile, in pyproject.toml) and the longest, tests/webui/test_console_browser.py, takes
# about a ninth of the suite's test time, so past 8 or 9 workers it alone sets the wall time (and
# each worker holds its own torch, MuJoCo and Chromium). `make test JOBS=1` runs one worker; JOBS=0
# runs the suite in the pytest process itself. pytest's failure fails make (whose status is then 2).
# (nproc counts the cores this process may use; without the OMP_* variables, which it obeys too.)
MAX_JOBS := 8
JOBS ?= $(shell n=$$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 1); \
	echo $$(( n < $(MAX_JOBS) ? n : $(MAX_JOBS) )))

test: install
	$(BIN)/python -m pytest -n $(JOBS) $(PYTEST_ARGS)

bench: install
	for f in bench/*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) rac-data .pytest_cache
