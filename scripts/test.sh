#!/usr/bin/env bash
# The whole test suite from nothing: venv, installs, lint, unit and integration tests.
set -euo pipefail
source "$(dirname "$0")/venv.sh"
cd "$repo"
exec python -m pytest test "$@"
