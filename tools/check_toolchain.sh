#!/usr/bin/env bash
# Fails with a clear message when a tool the setup needs is missing.
missing=()
for tool in python3 cmake g++ make; do
  command -v "$tool" > /dev/null || missing+=("$tool")
done
if ((${#missing[@]})); then
  echo "gevbev setup: missing ${missing[*]}." >&2
  echo "  The message package (msg_schemas/) is built with cmake and a C++ compiler." >&2
  echo "  On Debian/Ubuntu: apt-get install cmake g++ make python3-venv python3-dev" >&2
  exit 1
fi
if ! python3 -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
  echo "gevbev setup: python3 is $(python3 -V 2>&1); the ROS 2 Jazzy wheels need Python 3.11." >&2
  exit 1
fi
if ! python3 -c 'import sysconfig, os; h = sysconfig.get_paths()["include"]; exit(not os.path.exists(h + "/Python.h"))'; then
  echo "gevbev setup: Python headers missing (Python.h). On Debian: apt-get install python3-dev" >&2
  exit 1
fi
