#!/usr/bin/env bash
# The main job from nothing: venv, installs, then the thesis campaign (quick subset) over
# the node graph on the simulator, each run recorded as a bag and analysed.
# Extra arguments go to the campaign (e.g. --full, --processes, --out DIR).
set -euo pipefail
# Progress from the first second (issue 21): the venv step is silent for ~40 s otherwise.
start=$SECONDS
echo "main.sh: setting up .venv (about 40 s with a warm pip cache; pip output: .venv/pip.log)"
source "$(dirname "$0")/venv.sh"
echo "main.sh: .venv ready after $((SECONDS - start)) s; starting the campaign"
cd "$repo"
# Outside test/conftest.py's 1..101 pool: a campaign in a domain of that pool beside a running
# test suite shared its messages (lockstep stalls of 30 s, figures of 30 %; issue 18).
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-142}
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
exec campaign --out "${PFR_OUT:-out/campaign-$(date +%Y%m%d-%H%M%S)}" "$@"
