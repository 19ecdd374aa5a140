#!/usr/bin/env bash
# Build lb_consensus_msgs and lb_consensus with colcon into a scratch workspace, as a ROS 2
# Jazzy user would (`colcon build`), and check that `ros2 run` would find the executables.
# Usage: scripts/colcon_check.sh VENV
set -euo pipefail
venv="$(cd "$1" && pwd)"
src="$(cd "$(dirname "$0")/.." && pwd)"
ws="$(mktemp -d /tmp/lb_colcon_ws.XXXXXX)"
trap 'rm -rf "$ws"' EXIT
mkdir -p "$ws/src"
ln -s "$src/msg_defs" "$ws/src/lb_consensus_msgs"
# The package itself is copied without msg_defs: colcon does not look inside a package.
mkdir -p "$ws/src/lb_consensus"
cp -r "$src/lb_consensus" "$src/resource" "$src/config" "$src/setup.py" "$src/setup.cfg" \
  "$src/package.xml" "$ws/src/lb_consensus/"
export PATH="$venv/bin:$PATH"
export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
cd "$ws"
echo "colcon-check: building in $ws"
colcon --log-base "$ws/log" build --base-paths src --build-base "$ws/build" --install-base "$ws/install" \
  --cmake-args -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF \
  --event-handlers console_cohesion- 2>&1 | tail -n 20
packages=$(colcon list --base-paths src --names-only | sort | tr '\n' ' ')
echo "colcon-check: packages found: $packages"
fail=0
for exe in load_agent; do
  if [ -x "$ws/install/lb_consensus/lib/lb_consensus/$exe" ]; then
    echo "colcon-check: ros2 run lb_consensus $exe -> install/lb_consensus/lib/lb_consensus/$exe"
  else
    echo "colcon-check: FAILED: install/lb_consensus/lib/lb_consensus/$exe is missing" >&2; fail=1
  fi
done
for f in share/lb_consensus/package.xml share/ament_index/resource_index/packages/lb_consensus \
         share/lb_consensus_msgs/msg/LoadStamped.msg; do
  d=lb_consensus; case "$f" in *msgs*) d=lb_consensus_msgs;; esac
  if [ -e "$ws/install/$d/$f" ]; then echo "colcon-check: installed $d/$f"
  else echo "colcon-check: FAILED: $d/$f not installed" >&2; fail=1; fi
done
exit $fail
