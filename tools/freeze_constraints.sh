#!/usr/bin/env bash
# Rewrite constraints.txt from .venv (after an upgrade has been tested: make test, make demo).
# Usage: .venv/bin/pip install -U <pkg> && make test && bash tools/freeze_constraints.sh
set -euo pipefail
cd "$(dirname "$0")/.."
# constraints.txt is what CI ran: CI's Python with every extra (make setup, REFINE=1). A freeze
# from another Python or without torch would add or drop pins (pip freeze lists setuptools from
# 3.12 on; there the torch pin brings the CUDA stack; REFINE=0 drops torch's dependencies).
ci_python=3.11
py=$(.venv/bin/python -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$py" != "$ci_python" ]; then
  echo "freeze_constraints: .venv is Python $py; constraints.txt holds CI's Python $ci_python" >&2
  exit 1
fi
if ! .venv/bin/python -c 'import torch' 2>/dev/null; then
  echo "freeze_constraints: .venv has no torch (made with REFINE=0?); make setup with REFINE=1 first" >&2
  exit 1
fi
{
  echo "# The versions CI and the tests were last run with (pip freeze of .venv, less mocapd and torch:"
  echo "# torch is pinned in the Makefile). make installs under these constraints so that a fresh"
  echo "# clone gets what was tested; refresh with tools/freeze_constraints.sh after an upgrade is tested."
  .venv/bin/pip freeze | grep -v -E '^#|^-e|^torch=='
} > constraints.txt
echo "constraints.txt: $(grep -vc '^#' constraints.txt) pins"
