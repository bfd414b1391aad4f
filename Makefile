# Set-up is part of every target: a fresh clone needs only `make demo` or `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# Headless GL: mgpp picks EGL, else OSMesa (src/mgpp/sim/gl.py); set MUJOCO_GL to force one.

.PHONY: demo test lint format docs bench clean-venv lerobot-venv

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# The install is ~7 GB (torch's PyPI wheel pulls its CUDA libraries) and CI once ran out of disk here:
# --no-cache-dir keeps pip from storing a second copy of what it downloads.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q --no-cache-dir -e ".[dev]"
	$(PY) -m mgpp.sim.gl
	$(PY) -m mgpp.render.build
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mgpp quickstart

# Two pytest workers with one OpenMP thread each: most tests run one core (MuJoCo, subprocess start-up),
# and two 2-thread torch jobs on 2 cores collapse (the rasterizer: 13 ms -> 238 ms). `$(PY) -m pytest`: serial.
# The docs build first (seconds): --strict fails on a broken link or anchor, or a page left out of the nav.
TEST_WORKERS ?= 2
test: $(STAMP) lerobot-venv
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/ruff format --check src tests bench
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict
	OMP_NUM_THREADS=1 $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile

# LeRobot's own LeRobotDataset, for the test that loads `mgpp export --format lerobot` with it: a venv of its
# own over .venv (~300 MB, ~40 s; kept while tests/data/lerobot/lerobot_requirements.txt is unchanged).
# Where it cannot be built (no package index) it says why and that test skips with the same reason.
lerobot-venv: $(STAMP)
	-$(PY) tests/data/lerobot/lerobot_env.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/ruff format --check src tests bench

format: $(STAMP)
	$(VENV)/bin/ruff format src tests bench
	$(VENV)/bin/ruff check --fix src tests bench

# The docs site with live reload on http://127.0.0.1:8000 (mkdocs.yml; pages under docs/).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

bench: $(STAMP)
	$(PY) bench/sim_obs.py
	$(PY) bench/experts.py
	$(PY) bench/render.py
	$(PY) bench/voxelize.py
	$(PY) bench/language.py
	$(PY) bench/samples.py
	$(PY) bench/train_step.py
	$(PY) bench/eval.py   # needs a run: make demo first

clean-venv:
	rm -rf $(VENV) .venv-lerobot
