#!/usr/bin/env bash
# make colcon-check: what a ROS 2 Jazzy user does with this repository, from a plain clone.
#   1. git clone into a scratch ws/src/lb_consensus (no copying, no layout of our own);
#   2. the one build command of the README (both packages: colcon does not look inside a
#      package, so msg_defs/ is named with --base-paths);
#   3. in a clean shell (env -i): source install/setup.bash and run the six-node demo from
#      the install space: lb-launch from install/lb_consensus/lib/lb_consensus, which finds
#      every node executable through the ament index; a bag is written and lb-analyze
#      (also from the install space) balances its job ledger.
# Usage: scripts/colcon_check.sh VENV    (LB_COLCON_KEEP=1 keeps the workspace)
set -euo pipefail
venv="$(cd "$1" && pwd)"
py="$venv/bin/python"
repo="$(cd "$(dirname "$0")/.." && pwd)"
ws="$(mktemp -d /tmp/lb_colcon_ws.XXXXXX)"
if [ "${LB_COLCON_KEEP:-0}" = 1 ]; then trap 'echo "colcon-check: kept $ws"' EXIT
else trap 'rm -rf "$ws"' EXIT; fi
fail() { echo "colcon-check: FAILED: $*" >&2; exit 1; }

mkdir -p "$ws/src"
git clone -q "$repo" "$ws/src/lb_consensus"
echo "colcon-check: cloned $(git -C "$repo" rev-parse --short HEAD) into $ws/src/lb_consensus"

# The ROS 2 prefix is the venv (ROS 2 Jazzy from PyPI); on a ROS 2 install it is
# /opt/ros/jazzy, sourced. colcon and cmake run on the venv's interpreter.
export PATH="$venv/bin:$PATH" AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
cd "$ws"
build=(colcon build --base-paths src/lb_consensus src/lb_consensus/msg_defs)
echo "colcon-check: \$ ${build[*]}"
if ! "$py" "$venv/bin/colcon" --log-base "$ws/log" build \
    --base-paths src/lb_consensus src/lb_consensus/msg_defs \
    --cmake-args -DPython3_EXECUTABLE="$py" -DBUILD_TESTING=OFF \
    --event-handlers console_cohesion- >"$ws/build.out" 2>&1; then
  tail -n 40 "$ws/build.out" >&2
  fail "colcon build (logs: $ws/log; LB_COLCON_KEEP=1 keeps them)"
fi
# (the venv is a prefix without colcon's local_setup.* files; colcon-ros warns about that)
grep -v -e "doesn't contain any 'local_setup" -e '^$' "$ws/build.out" || true
packages=$("$py" "$venv/bin/colcon" list --base-paths src/lb_consensus \
  src/lb_consensus/msg_defs --names-only | sort | tr '\n' ' ')
echo "colcon-check: packages built: $packages"
[ "$packages" = "lb_consensus lb_consensus_msgs " ] || fail "expected lb_consensus lb_consensus_msgs"
for f in lb_consensus/share/lb_consensus/launch/lb.launch.py \
         lb_consensus/share/lb_consensus/config/six_node.yaml \
         lb_consensus_msgs/share/lb_consensus_msgs/msg/LoadStamped.msg; do
  [ -e "install/$f" ] || fail "install/$f not installed"
done

# A clean shell: nothing of this one but HOME; the ROS prefix (the venv) and the
# install space sourced, as `source /opt/ros/jazzy/setup.bash; source install/setup.bash`.
demo=$(cat <<'EOF'
set -euo pipefail
export AMENT_PREFIX_PATH="$LB_VENV"            # what sourcing /opt/ros/jazzy would set
set +u; . install/setup.bash; set -u     # (colcon's scripts read unset variables)
lib=install/lb_consensus/lib/lb_consensus
python3=$(head -n 1 "$lib/lb-launch" | cut -c3-)
"$python3" - <<'PY'
import sys
from ament_index_python.packages import get_package_prefix
import lb_consensus, lb_consensus_msgs
from lb_consensus.nodes.launch_plan import executable
here = [lb_consensus.__file__, lb_consensus_msgs.__file__, executable('load_agent'),
        get_package_prefix('lb_consensus')]
bad = [p for p in here if '/install/' not in p]
print('colcon-check: from the install space:', *(p.split('/install/')[-1] for p in here))
sys.exit(f'colcon-check: FAILED: not from install/: {bad}' if bad else 0)
PY
"$lib/lb-launch" install/lb_consensus/share/lb_consensus/config/six_node.yaml --mode jobs \
  --duration "$LB_DURATION" --bag "$PWD/demo/bag" > demo.out 2>&1 || { cat demo.out; exit 1; }
grep -E '^  \$ |started the run|bag written' demo.out | sed 's/^/colcon-check: /'
# every process lb-launch started came from the install space (its commands.json)
"$python3" - demo/bag.logs/commands.json "$PWD/$lib" <<'PY'
import json, sys
cmds, lib = json.load(open(sys.argv[1])), sys.argv[2]
bad = {name: cmd[0] for name, cmd in cmds.items() if not cmd[0].startswith(lib + '/')}
print(f'colcon-check: {len(cmds)} processes, each from install/lb_consensus/lib/lb_consensus'
      if not bad else f'colcon-check: FAILED: not from the install space: {bad}')
sys.exit(1 if bad else 0)
PY
"$lib/lb-analyze" demo/bag --out demo/analysis --json > demo/analysis.json
"$python3" - demo/analysis.json <<'PY'
import json, sys
led = json.load(open(sys.argv[1]))['ledger']  # docs/results.md: JobLedger
s, c = led['status'], led['counts']
print(f"colcon-check: lb-analyze: ledger {'balanced' if led['balanced'] else 'NOT balanced'} "
      f"({s['arrived']} jobs: {s['completed']} completed, {s['queued']} queued, "
      f"{s['in_flight']} in flight; {c['lost']} lost, {c['double_completion']} doubled)")
sys.exit(0 if led['balanced'] else 1)
PY
EOF
)
cd "$ws"
if ! env -i HOME="$HOME" PATH=/usr/bin:/bin LB_VENV="$venv" \
    LB_DURATION="${LB_COLCON_DURATION:-10}" ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-0}" \
    ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}" \
    bash -c "$demo"; then
  fail "the demo from the install space (workspace: $ws; LB_COLCON_KEEP=1 keeps it)"
fi
echo "colcon-check: passed"
