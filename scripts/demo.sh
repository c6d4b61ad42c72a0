#!/usr/bin/env bash
# The main demo: sim_node runs HalfCheetahDir, policy_node runs the shipped agent, over DDS on
# loopback. The sim prints each episode's return, the policy node the belief as it changes.
#   scripts/demo.sh [EPISODES] [extra sim_node --ros-args ...]
#   RECORD=run.mcap scripts/demo.sh ...   # also record the run, then replay it and report on it
#   DEMO_ENV=TreasureMountain scripts/demo.sh   # the shipped agent of another environment (HyperX here)
#   PARTNER=t4t-2 DEMO_ENV=GameOfChicken BELIEF_LOG_PERIOD=1 scripts/demo.sh 2   # the other driver a partner_node
# It ends when the sim has run its episodes, or at once, non-zero, when any node fails.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
usage="usage: scripts/demo.sh [EPISODES (default 4)] [extra sim_node --ros-args ...]"
episodes=${1:-4}
shift || true
if [[ ! $episodes =~ ^[1-9][0-9]*$ ]]; then
  echo "demo: EPISODES must be a whole number of at least 1, got '$episodes'; $usage" >&2
  exit 2
fi
env_id=${DEMO_ENV:-HalfCheetahDir}
checkpoints=("$root"/checkpoints/"$env_id"-*.safetensors)
if [[ ! -f "${checkpoints[0]}" ]]; then
  echo "demo: no shipped checkpoint for $env_id in $root/checkpoints" >&2
  exit 1
fi
if [[ -n "${RECORD:-}" && -e "$RECORD" ]]; then
  echo "demo: $RECORD exists and a recording is never overwritten: remove it or choose another RECORD" >&2
  exit 1
fi
python=$("$root/scripts/setup_env.sh")
source "$root/scripts/ros_env.sh"

declare -A names=()  # pid -> node, for each node not yet reaped
start_node() {  # NAME MODULE [ARGS...]: run a node in the background
  local name=$1
  shift
  "$python" -m "$@" &
  names[$!]=$name
}
stop_nodes() {
  # SIGTERM, which the nodes take as Ctrl-C; a node still importing simply ends (SIGINT would be
  # lost: a background job ignores it until the node installs its handler). SIGKILL after 5 s.
  local pid
  for pid in "${!names[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for _ in {1..50}; do
    [[ -z "$(jobs -rp)" ]] && break
    sleep 0.1
  done
  for pid in $(jobs -rp); do kill -KILL "$pid" 2>/dev/null || true; done
  wait
  names=()
}
trap stop_nodes EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

if [[ $env_id == MultiStageGridworld ]]; then  # why its left-hand tasks earn about -4
  echo "note: the shipped agent learnt one route. Where G1 is in a right-hand corner of the middle room (g1_x=+8)" \
    "and G2 in the right-hand room, it reaches G1, G2 and back to G3 (returns 2,100-3,600)."
  echo "note: where G1 is on the left (g1_x=+6) it checks the right-hand corners, passes (6, 2) to the left-hand room" \
    "and waits in its top row: G1 only at (6, 2), G2 only at (0, 2), never G3. Returns: -5.00 no goal (50 steps" \
    "at -0.1), -3.90 one step on G1, about 360 G2."
fi
listeners=1
if [[ -n "${RECORD:-}" ]]; then
  start_node recorder_node fastadapt_ros.recorder_node --ros-args -p output:="$RECORD"
  # The sim holds its first transition until the recorder listens too, which the recorder does
  # once it has matched the publishers of the policy node's and the sim's per-step topics.
  listeners=2
fi
sim_args=()
if [[ -n "${PARTNER:-}" ]]; then  # the other agent of a two-agent game as a node of its own
  start_node partner_node sim_bridge.partner_node --ros-args -p env:="$env_id" -p strategy:="$PARTNER"
  sim_args=(-p partner:=true)
fi
start_node policy_node fastadapt_ros.policy_node --ros-args -p checkpoint:="${checkpoints[0]}" \
  -p belief_log_period:="${BELIEF_LOG_PERIOD:-25}"
# Seed 2 draws "run forwards", then "run backwards": the agent must tell them apart online.
start_node sim_node sim_bridge.sim_node --ros-args -p env:="$env_id" -p seed:=2 -p max_episodes:="$episodes" \
  -p min_subscribers:=$listeners "${sim_args[@]}" "$@"
sim=$!
status=0
wait -n -p ended "${!names[@]}" || status=$?
if [[ $ended != "$sim" || $status != 0 ]]; then
  echo "demo: ${names[$ended]} ended (exit status $status) before the episodes were done; stopping the others" >&2
  exit 1
fi
unset "names[$sim]"
stop_nodes
if [[ -n "${RECORD:-}" ]]; then
  "$python" -m fastadapt_ros.replay "$RECORD"
  "$python" -m fastadapt_ros.recording_report "$RECORD"
fi
