#!/usr/bin/env bash
# Create .venv (if missing) and install diffrl-bench with every simulator and its test extras. torch is pinned to the CPU
# build that lies on these machines' disk (pip finds it through its configured find-links); installing
# it first keeps any dependency from pulling a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e ".[all,test]"
# headless rendering for `bench eval --video` (MuJoCo's OSMesa backend), a Debian package
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null 2>&1 \
      || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null)) \
      || echo "warning: could not install libosmesa6; bench eval --video needs it"
  else
    echo "warning: libOSMesa is missing (apt-get install libosmesa6); bench eval --video needs it"
  fi
fi
