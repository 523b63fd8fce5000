# bevdiffloc: one command to set up, one to run the main job, one to test.
#   make setup   create .venv (pinned deps), install the project, build tf2_msgs into .venv where no
#                tf2_msgs is importable (interfaces/), colcon-build the ament package
#   make demo    set up if needed, then localise the sample bag live (replayer -> localizer node)
#   make test    run the test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# tf2_msgs/msg/TFMessage, built from its definition by interfaces/build_tf2_msgs.py (not on PyPI)
INTERFACES := interfaces/build_tf2_msgs.py interfaces/requirements-build.txt \
	interfaces/tf2_msgs/package.xml interfaces/tf2_msgs/CMakeLists.txt $(wildcard interfaces/tf2_msgs/msg/*.msg)
SETUP_INPUTS := requirements.txt setup.py setup.cfg package.xml $(INTERFACES)
STAMP := $(VENV)/.bevdiffloc-setup-$(shell cat $(SETUP_INPUTS) | sha1sum | cut -c1-12)

.PHONY: setup build demo test bench lint clean

setup: $(STAMP) build

$(STAMP): $(SETUP_INPUTS)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) interfaces/build_tf2_msgs.py
	touch $(VENV)/COLCON_IGNORE
	rm -f $(VENV)/.bevdiffloc-setup-*
	touch $(STAMP)

# colcon builds the ament_python package into install/ (lib/bevdiffloc_ros/<executables>).
build: $(STAMP)
	@mkdir -p log && source $(VENV)/bin/activate && colcon --log-base log build --paths . --symlink-install \
		--build-base build --install-base install --event-handlers console_direct- > log/colcon-build.txt 2>&1 \
		|| (cat log/colcon-build.txt; exit 1)
	@echo "colcon: install/bevdiffloc_ros built"

demo: setup
	$(VENV)/bin/live_demo

test: setup
	source $(VENV)/bin/activate && $(PY) -m pytest -q tests

bench: setup
	for b in bench/bench_*.py; do $(PY) $$b; done

lint: setup
	$(VENV)/bin/ruff check bevdiffloc_core bevdiffloc_ros tests bench tools interfaces

clean:
	rm -rf build install log
