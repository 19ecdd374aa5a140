#!/usr/bin/env bash
# Build lb_consensus_msgs and lb_consensus with colcon into a scratch workspace, as a ROS 2
# Jazzy user would (`colcon build`), and check that `ros2 run` would find the executables
# and that the built message package imports from the install space.
# Usage: scripts/colcon_check.sh VENV    (LB_COLCON_KEEP=1 keeps the workspace)
set -euo pipefail
venv="$(cd "$1" && pwd)"
py="$venv/bin/python"
src="$(cd "$(dirname "$0")/.." && pwd)"
ws="$(mktemp -d /tmp/lb_colcon_ws.XXXXXX)"
if [ "${LB_COLCON_KEEP:-0}" = 1 ]; then trap 'echo "colcon-check: kept $ws"' EXIT
else trap 'rm -rf "$ws"' EXIT; fi
mkdir -p "$ws/src"
ln -s "$src/msg_defs" "$ws/src/lb_consensus_msgs"
# The package itself is copied without msg_defs: colcon does not look inside a package.
mkdir -p "$ws/src/lb_consensus"
cp -r "$src/lb_consensus" "$src/resource" "$src/config" "$src/setup.py" "$src/setup.cfg" \
  "$src/package.xml" "$ws/src/lb_consensus/"
export PATH="$venv/bin:$PATH"
export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
# colcon (and through it cmake, setup.py) runs on the venv's interpreter.
colcon() { "$py" "$venv/bin/colcon" --log-base "$ws/log" "$@"; }
cd "$ws"
echo "colcon-check: building in $ws"
# The venv is a prefix without colcon's local_setup.* files; colcon-ros warns about that.
if ! colcon build --base-paths src --build-base "$ws/build" --install-base "$ws/install" \
    --cmake-args -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF \
    --event-handlers console_cohesion- >"$ws/build.out" 2>&1; then
  tail -n 40 "$ws/build.out" >&2
  echo "colcon-check: FAILED: colcon build (logs: $ws/log; LB_COLCON_KEEP=1 keeps them)" >&2
  exit 1
fi
grep -v -e "doesn't contain any 'local_setup" -e '^$' "$ws/build.out" || true
packages=$(colcon list --base-paths src --names-only | sort | tr '\n' ' ')
echo "colcon-check: packages found: $packages"
fail=0
[ "$packages" = "lb_consensus lb_consensus_msgs " ] || {
  echo "colcon-check: FAILED: expected packages lb_consensus lb_consensus_msgs" >&2; fail=1; }
for exe in load_agent; do
  f="$ws/install/lb_consensus/lib/lb_consensus/$exe"
  if [ -x "$f" ] && [ "$(head -n 1 "$f")" = "#!$py" ]; then
    echo "colcon-check: ros2 run lb_consensus $exe -> install/lb_consensus/lib/lb_consensus/$exe"
  else
    echo "colcon-check: FAILED: install/lb_consensus/lib/lb_consensus/$exe missing" \
      "or not run by $py" >&2; fail=1
  fi
done
for f in share/lb_consensus/package.xml share/ament_index/resource_index/packages/lb_consensus \
         share/lb_consensus_msgs/msg/LoadStamped.msg; do
  d=lb_consensus; case "$f" in *msgs*) d=lb_consensus_msgs;; esac
  if [ -e "$ws/install/$d/$f" ]; then echo "colcon-check: installed $d/$f"
  else echo "colcon-check: FAILED: $d/$f not installed" >&2; fail=1; fi
done
# Source the install space as a user would, then import the messages (Python module and
# typesupport extension must come from install/, not from the copy built into the venv).
if ! ( set +u; . "$ws/install/setup.sh"; "$py" - "$ws/install" <<'PY'
import sys
install = sys.argv[1]
import lb_consensus_msgs.msg as m
type(m.LoadStamped).__import_type_support__()
m.LoadStamped()
mods = [m.__file__] + [l.split()[-1] for l in open('/proc/self/maps')
                       if 'lb_consensus_msgs_s__rosidl_typesupport_c' in l][:1]
bad = [p for p in mods if not p.startswith(install + '/')]
if len(mods) < 2 or bad:
    sys.exit(f'colcon-check: FAILED: lb_consensus_msgs not imported from {install}: {mods}')
print('colcon-check: import lb_consensus_msgs.msg.LoadStamped from install/lb_consensus_msgs/'
      + mods[0][len(install) + 1:].split('/', 1)[1].rsplit('/', 2)[0])
PY
); then fail=1; fi
exit $fail
