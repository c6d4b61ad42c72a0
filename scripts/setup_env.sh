#!/usr/bin/env bash
# Create the virtual environment .venv with the pinned dependencies, unless it is already
# there and up to date with requirements.txt. Source it or run it; it prints the venv's python.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv"
stamp="$venv/.requirements.sha256"
want=$(sha256sum "$root/requirements.txt" | cut -d' ' -f1)

if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  # The ROS 2 Jazzy wheels are built for CPython 3.11.
  python=$(command -v python3.11 || command -v python3)
  "$python" -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required"' >&2
  echo "setting up $venv (one time; a few minutes)" >&2
  # From scratch: upgrading in place can leave files of the old versions behind (MuJoCo's plugins).
  "$python" -m venv --clear "$venv"
  "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
  # torch's CPU build is on PyTorch's own index only; alone and without its dependencies, so that
  # nothing else is looked up there.
  "$venv/bin/python" -m pip install --quiet --no-deps --retries 0 --timeout 20 \
    --extra-index-url https://download.pytorch.org/whl/cpu "$(grep -E '^torch==' "$root/requirements.txt")" >&2
  "$venv/bin/python" -m pip install --quiet -r "$root/requirements.txt" >&2
  echo "$want" >"$stamp"
fi
echo "$venv/bin/python"
