# Sourced by scripts/main.sh and scripts/test.sh: make .venv and install what the project needs.
# Requirements are installed once per change of the requirements files (stamp in .venv);
# the package itself is reinstalled (non-editable, so data_files and lib/ launchers exist)
# on every call, which takes a few seconds.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$repo/.venv"
if [ ! -x "$venv/bin/python" ]; then
  if ! python3 -m venv "$venv" 2>/dev/null; then
    # Debian's python3 needs python3-venv for ensurepip.
    apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    python3 -m venv "$venv"
  fi
fi
stamp="$venv/.requirements.sha256"
want=$(cat "$repo/requirements.txt" "$repo/requirements-test.txt" | sha256sum | cut -d' ' -f1)
# pip's output goes to a log, shown only when it fails: this machine's pip configuration
# warns about every missing local index folder, which buries the test output.
pip_log="$venv/pip.log"
pip_install() {
  if ! "$venv/bin/python" -m pip install -q "$@" >"$pip_log" 2>&1; then
    cat "$pip_log" >&2
    echo "pip install $* failed (log: $pip_log)" >&2
    return 1
  fi
}
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  pip_install --upgrade pip
  pip_install -r "$repo/requirements.txt" -r "$repo/requirements-test.txt"
  echo "$want" > "$stamp"
fi
pip_install --no-deps --force-reinstall "$repo"
rm -rf "$repo/build" "$repo"/*.egg-info
export PATH="$venv/bin:$PATH"
# ros2 run finds <prefix>/lib/piezo_flapper_ros/<exe> through the ament index on this path.
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
