#!/usr/bin/env bash
# Rewrite constraints.txt from .venv (after an upgrade has been tested: make test, make demo).
# Usage: .venv/bin/pip install -U <pkg> && make test && bash tools/freeze_constraints.sh
set -euo pipefail
cd "$(dirname "$0")/.."
{
  echo "# The versions CI and the tests were last run with (pip freeze of .venv, less mocapd and torch:"
  echo "# torch is pinned in the Makefile). make installs under these constraints so that a fresh"
  echo "# clone gets what was tested; refresh with tools/freeze_constraints.sh after an upgrade is tested."
  .venv/bin/pip freeze | grep -v -E '^#|^-e|^torch=='
} > constraints.txt
echo "constraints.txt: $(grep -vc '^#' constraints.txt) pins"
