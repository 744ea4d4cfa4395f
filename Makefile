# Two commands do everything: `make demo` and `make test`. Each creates .venv when
# it is missing and (re)installs the pinned dependencies and the package only when
# requirements.txt or the packaging files changed (stamp file .venv/.installed);
# `make test` adds the test and lint tools of requirements-dev.txt (.venv/.installed-dev).

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev
PYTEST_ARGS ?=

.PHONY: test demo bench gpu-prep lint venv clean

venv: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)

# vision_msgs and tf2_msgs come from no wheel: build_interfaces.py compiles interfaces/ into the venv once (and
# again when those files change), unless the venv's Python can already import them (a sourced ROS install).
INTERFACE_FILES := $(wildcard interfaces/*/* interfaces/*/msg/*) scripts/build_interfaces.py

$(STAMP): requirements.txt setup.py setup.cfg package.xml $(INTERFACE_FILES) | $(PY)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.txt
	$(PY) -m pip install --disable-pip-version-check -q --no-deps -e .
	$(PY) scripts/build_interfaces.py --prefix $(VENV)
	@touch $(STAMP)

$(DEV_STAMP): requirements-dev.txt $(STAMP)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements-dev.txt
	@touch $(DEV_STAMP)

lint: $(DEV_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(PY) -m pytest $(PYTEST_ARGS)

demo: $(STAMP)
	$(VENV)/bin/rgbd-pose demo

bench: $(STAMP)
	$(VENV)/bin/rgbd-pose bench --out bench_out

# the benchmark frame for scripts/gpu_check.sh (the GPU machine has no pybullet): carry gpu_cache
gpu-prep: $(STAMP)
	RGBD_POSE_CACHE=gpu_cache $(PY) -c "from rgbd_pose.bench import bench_frame; bench_frame()"

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .ruff_cache bench_out gpu_cache gpu_out
