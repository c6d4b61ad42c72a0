#!/usr/bin/env bash
# The main demo: sim_node runs HalfCheetahDir, policy_node runs the shipped agent, over DDS on
# loopback. The sim prints each episode's return, the policy node the belief as it changes.
#   scripts/demo.sh [EPISODES] [extra sim_node --ros-args ...]
#   RECORD=run.mcap scripts/demo.sh ...   # also record the run, then replay it and report on it
#   DEMO_ENV=TreasureMountain scripts/demo.sh   # the shipped agent of another environment (HyperX here)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
python=$("$root/scripts/setup_env.sh")
source "$root/scripts/ros_env.sh"
episodes=${1:-4}
shift || true
env_id=${DEMO_ENV:-HalfCheetahDir}
checkpoints=("$root"/checkpoints/"$env_id"-*.safetensors)
if [[ ! -f "${checkpoints[0]}" ]]; then
  echo "no shipped checkpoint for $env_id in $root/checkpoints" >&2
  exit 1
fi

pids=()
stop_nodes() {
  for pid in "${pids[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
  pids=()
}
trap stop_nodes EXIT
listeners=1
if [[ -n "${RECORD:-}" ]]; then
  "$python" -m fastadapt_ros.recorder_node --ros-args -p output:="$RECORD" &
  pids+=($!)
  listeners=2  # the sim holds its first transition until the recorder listens too
fi
"$python" -m fastadapt_ros.policy_node --ros-args -p checkpoint:="${checkpoints[0]}" -p belief_log_period:=25 &
pids+=($!)
# Seed 2 draws "run forwards", then "run backwards": the agent must tell them apart online.
"$python" -m sim_bridge.sim_node --ros-args -p env:="$env_id" -p seed:=2 -p max_episodes:="$episodes" \
  -p min_subscribers:=$listeners "$@"
stop_nodes
if [[ -n "${RECORD:-}" ]]; then
  "$python" -m fastadapt_ros.replay "$RECORD"
  "$python" -m fastadapt_ros.recording_report "$RECORD"
fi
