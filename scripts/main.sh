#!/usr/bin/env bash
# The main job from nothing: venv, installs, then the thesis campaign (quick subset) over
# the node graph on the simulator, each run recorded as a bag and analysed.
# Extra arguments go to the campaign (e.g. --full, --processes, --out DIR).
set -euo pipefail
source "$(dirname "$0")/venv.sh"
cd "$repo"
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
exec campaign --out "${PFR_OUT:-out/campaign-$(date +%Y%m%d-%H%M%S)}" "$@"
