#!/usr/bin/env bash
# The whole test suite from nothing: venv, installs, lint, unit and integration tests.
set -euo pipefail
source "$(dirname "$0")/venv.sh"
cd "$repo"
# -rs: a skip says why in the summary (the real-time tests skip on a host that
# does not keep its deadlines). --durations: the slowest tests, against pytest.ini's timeout.
# -n: test files spread over PFR_TEST_WORKERS pytest-xdist workers (2, for this 2-core
# machine; 0 runs them in this process), whole files each (--dist loadfile) so that a
# module's shared runs are made once, in test/conftest.py's order (longest files first,
# --no-loadscope-reorder keeps it); a test marked `alone` runs with none beside it.
pytest=(python -m pytest -rs --durations=10 -n "${PFR_TEST_WORKERS:-2}" --dist loadfile
        --no-loadscope-reorder test "$@")
# Fast DDS leaves its shared-memory files in /dev/shm when a process is SIGKILLed, as the
# fault tests do. As root the suite gets a /dev/shm of its own (a private mount namespace
# and tmpfs) that goes with it; otherwise test/conftest.py removes, at the end, the
# unlocked Fast DDS files that appeared during the run.
if [ "$(id -u)" = 0 ] && [ -z "${PFR_PRIVATE_SHM:-}" ] && command -v unshare >/dev/null \
    && unshare --mount true 2>/dev/null; then
  export PFR_PRIVATE_SHM=1
  exec unshare --mount --propagation private sh -c \
    'mount -t tmpfs -o mode=1777,size=50% pfr-shm /dev/shm && exec "$@"' sh "${pytest[@]}"
fi
exec "${pytest[@]}"
