#!/usr/bin/env bash
# Set up the environment if missing, then run the whole test suite. Extra arguments go to pytest.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
python=$("$root/scripts/setup_env.sh")
source "$root/scripts/ros_env.sh"
cd "$root"
set +e
PYTHONFAULTHANDLER=1 "$python" -m pytest -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: the suite is missing, which is a failure" >&2
  exit 1
fi
exit "$rc"
