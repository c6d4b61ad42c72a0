#!/usr/bin/env bash
# The main demo: sim_node runs HalfCheetahDir, policy_node runs the shipped agent, over DDS on
# loopback. The sim prints each episode's return, the policy node the belief as it changes.
#   scripts/demo.sh [EPISODES] [extra sim_node --ros-args ...]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
python=$("$root/scripts/setup_env.sh")
source "$root/scripts/ros_env.sh"
episodes=${1:-4}
shift || true

"$python" -m fastadapt_ros.policy_node --ros-args -p belief_log_period:=25 &
policy=$!
trap 'kill -INT $policy 2>/dev/null || true; wait $policy 2>/dev/null || true' EXIT
# Seed 2 draws "run forwards", then "run backwards": the agent must tell them apart online.
"$python" -m sim_bridge.sim_node --ros-args -p env:=HalfCheetahDir -p seed:=2 -p max_episodes:="$episodes" "$@"
