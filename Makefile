# gevbev: `make demo` and `make test` on a fresh Debian 12 / Python 3.11 machine.
# Each step leaves a stamp in .venv, so re-running is fast when nothing changed.

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
ABS_VENV = $(abspath $(VENV))
MSG_BUILD := build/msg_schemas
MSG_FILES := $(wildcard msg_schemas/msg/*.msg) msg_schemas/CMakeLists.txt msg_schemas/package.xml
PKG_FILES := setup.py setup.cfg package.xml $(wildcard scripts/*) $(wildcard config/*) $(wildcard launch/*)
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: env demo test lint typecheck pytest bench clean help
help:
	@echo "make demo   set up .venv (pinned), build the messages, run the demo on the sample bag"
	@echo "make test   set up as above, then ruff, mypy, pytest"
	@echo "make bench  benchmarks (figures into docs/)"

env: $(VENV)/.stamp-pkg

$(VENV)/.stamp-venv:
	@tools/check_toolchain.sh
	$(PYTHON) -m venv $(VENV)
	@touch $@

$(VENV)/.stamp-deps: requirements.txt $(VENV)/.stamp-venv
	$(PY) -m pip install -q -r requirements.txt
	@touch $@

# The interface package gevbev_msgs, built with cmake into the venv prefix (the ROS wheels
# lay the venv out like a ROS install prefix). The same package builds unchanged with colcon.
$(VENV)/.stamp-msgs: $(MSG_FILES) $(VENV)/.stamp-deps
	@tools/check_toolchain.sh
	rm -rf $(MSG_BUILD) && mkdir -p build
	AMENT_PREFIX_PATH=$(ABS_VENV) cmake -S msg_schemas -B $(MSG_BUILD) -DBUILD_TESTING=OFF \
	  -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_PREFIX=$(ABS_VENV) \
	  -DPython3_EXECUTABLE=$(ABS_VENV)/bin/python > $(MSG_BUILD).log 2>&1 \
	  || { tail -30 $(MSG_BUILD).log; echo "message package: cmake configure failed (log: $(MSG_BUILD).log)"; exit 1; }
	cmake --build $(MSG_BUILD) -j2 >> $(MSG_BUILD).log 2>&1 \
	  || { tail -30 $(MSG_BUILD).log; echo "message package: build failed (log: $(MSG_BUILD).log)"; exit 1; }
	cmake --install $(MSG_BUILD) >> $(MSG_BUILD).log 2>&1
	@touch $@

$(VENV)/.stamp-pkg: $(PKG_FILES) $(VENV)/.stamp-msgs
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) tools/link_data_files.py $(VENV)
	@touch $@

demo: env
	$(VENV)/bin/gevbev demo

lint: env
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: env
	$(VENV)/bin/mypy

pytest: env
	$(PY) -m pytest

test: lint typecheck pytest

bench: env
	$(PY) -m benchmarks

clean:
	rm -rf build $(VENV) *.egg-info
