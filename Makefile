# gevbev: `make demo` and `make test` on a fresh Debian 12 / Python 3.11 machine.
# Each step leaves a stamp in .venv, so re-running is fast when nothing changed.

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
ABS_VENV = $(abspath $(VENV))
MSG_BUILD := build/msg_schemas
MSG_FILES := $(wildcard msg_schemas/msg/*.msg) $(wildcard msg_schemas/cmake/*) msg_schemas/CMakeLists.txt \
  msg_schemas/package.xml
PKG_FILES := setup.py setup.cfg package.xml $(wildcard scripts/*) $(wildcard config/*) $(wildcard launch/*)
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# OpenMP busy-waiting makes 2-thread torch many times slower when the cores are shared
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: env demo test lint typecheck pytest bench clean help
help:
	@echo "make demo   set up .venv (pinned), build the messages, run the demo on the sample bag"
	@echo "make test   set up as above, then ruff, mypy, pytest"
	@echo "make bench  benchmarks (figures into docs/)"

env: $(VENV)/.stamp-pkg
	@tools/ensure_nftables.sh

$(VENV)/.stamp-venv:
	@tools/check_toolchain.sh
	$(PYTHON) -m venv $(VENV)
	@touch $@

$(VENV)/.stamp-deps: requirements.txt $(VENV)/.stamp-venv
	$(PY) -m pip install -q -r requirements.txt
	@touch $@

# ROS interface packages, built with cmake into the venv prefix (the ROS wheels lay the venv
# out like a ROS install prefix). msg_schemas/ builds unchanged with colcon in a ROS workspace.
# $(call build_iface,SOURCE_DIR,BUILD_DIR)
define build_iface
	@tools/check_toolchain.sh
	rm -rf $(2) && mkdir -p build
	AMENT_PREFIX_PATH=$(ABS_VENV) cmake -S $(1) -B $(2) -DBUILD_TESTING=OFF \
	  -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_PREFIX=$(ABS_VENV) \
	  -DPython3_EXECUTABLE=$(ABS_VENV)/bin/python > $(2).log 2>&1 \
	  || { tail -30 $(2).log; echo "$(1): cmake configure failed (log: $(2).log)"; exit 1; }
	cmake --build $(2) -j2 >> $(2).log 2>&1 \
	  || { tail -30 $(2).log; echo "$(1): build failed (log: $(2).log)"; exit 1; }
	cmake --install $(2) >> $(2).log 2>&1
endef

$(VENV)/.stamp-msgs: $(MSG_FILES) $(VENV)/.stamp-deps
	$(call build_iface,msg_schemas,$(MSG_BUILD))
	@touch $@

# The PyPI wheels have no tf2_msgs; /tf in our bags needs TFMessage. A real ROS install has it.
$(VENV)/.stamp-tf2: $(wildcard tools/vendor/tf2_msgs/*/*) $(VENV)/.stamp-deps
	if [ ! -d $(VENV)/share/tf2_msgs ] || [ -f $(VENV)/share/tf2_msgs/.gevbev-vendored ]; then \
	  $(MAKE) --no-print-directory vendor-tf2; fi
	@touch $@

.PHONY: vendor-tf2
vendor-tf2:
	$(call build_iface,tools/vendor/tf2_msgs,build/tf2_msgs)
	touch $(VENV)/share/tf2_msgs/.gevbev-vendored

$(VENV)/.stamp-pkg: $(PKG_FILES) $(VENV)/.stamp-msgs $(VENV)/.stamp-tf2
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
