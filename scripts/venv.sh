# Sourced by ./qmlp and ./run-tests: make sure .venv exists and holds this checkout's qmlp-ros.
# Creates the venv on first use and reinstalls only when pyproject.toml changed.
# Sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the caller set it (DDS stays on this machine).
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${QMLP_VENV:-$root/.venv}"
py="${PYTHON:-$(command -v python3.11 || command -v python3)}"
stamp="$VENV/.qmlp-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] && command -v flock > /dev/null; then
  # several qmlp commands started at once (background trainings, a test run) set up one at a
  # time: the first installs, the others wait for it and then find the stamp current
  mkdir -p "$(dirname "$VENV")"
  exec 9> "$VENV.lock"
  flock 9
fi
if [ ! -x "$VENV/bin/python" ]; then
  echo "qmlp: creating $VENV (first run: installs torch, rclpy, mujoco, ...; about a minute)" >&2
  "$py" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v '^WARNING: Location' >&2 || true
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "qmlp: installing qmlp-ros and its dependencies into $VENV" >&2
  # torch is pinned to 2.13.0, the CPU build (an open range would pull a multi-GB CUDA build)
  if ! "$VENV/bin/python" -m pip install -q -e "$root[dev,ray]" > "$VENV/.install.log" 2>&1; then
    grep -v '^WARNING: Location' "$VENV/.install.log" >&2
    echo "qmlp: installing failed (log above, also in $VENV/.install.log)" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
exec 9>&-
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
