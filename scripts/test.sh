#!/usr/bin/env bash
# The whole test suite from nothing: venv, installs, lint, unit and integration tests.
set -euo pipefail
source "$(dirname "$0")/venv.sh"
cd "$repo"
# -rs: a skip says why in the summary (the real-time tests skip on a host that
# does not keep its deadlines). --durations: the slowest tests, against pytest.ini's timeout.
exec python -m pytest -rs --durations=10 test "$@"
