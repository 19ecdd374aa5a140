#!/usr/bin/env bash
# Run the tests (or a chosen subset) N times in a row with every core kept busy.
#
#   scripts/test_stress.sh [-n N] [-b BUSY] [-o DIR] [--] [PYTEST_ARGS...]
#
# -n N     repetitions (default 1); each gets a ROS_DOMAIN_ID of its own
# -b BUSY  busy loops beside the tests (default: one per core, nice 0)
# -o DIR   where each repetition's pytest log goes (default runs/stress)
# PYTEST_ARGS: what pytest runs (default: the whole suite, as make test does); put -- before
#          them when they start with a dash (-- -k ledger, -- --durations=20)
#
# One line per repetition (passed / failed, seconds, pytest's summary), then a total;
# exit 1 if any repetition failed. The busy loops are stopped by their process ids on any
# exit (also Ctrl-C), so none is left behind.
set -uo pipefail
cd "$(dirname "$0")/.."

n=1
busy=$(nproc)
out=runs/stress
while getopts 'n:b:o:h' opt; do
    case $opt in
        n) n=$OPTARG ;;
        b) busy=$OPTARG ;;
        o) out=$OPTARG ;;
        *) sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; exit 2 ;;
    esac
done
shift $((OPTIND - 1))
for value in "$n" "$busy"; do
    if ! [[ $value =~ ^[0-9]+$ ]]; then
        echo "test_stress: -n and -b take a whole number, got '$value'" >&2
        exit 2
    fi
done
py=${PY:-.venv/bin/python}
if [[ ! -x $py ]]; then
    echo "test_stress: $py not found; run 'make setup' first" >&2
    exit 2
fi
mkdir -p "$out"

pids=()
stop_busy() {
    if ((${#pids[@]})); then
        kill "${pids[@]}" 2>/dev/null
        wait "${pids[@]}" 2>/dev/null
        pids=()
    fi
}
trap stop_busy EXIT
trap 'stop_busy; exit 130' INT TERM
for ((k = 0; k < busy; k++)); do
    nice -n 0 bash -c 'while :; do :; done' &
    pids+=($!)
done
echo "test_stress: $busy busy loop(s) (pids ${pids[*]:-none}); $n repetition(s) of:" \
     "pytest ${*:-(the whole suite)}; logs in $out/"

base=$(( ($$ % 90) + 10 ))
passed=0
failed=0
for ((i = 1; i <= n; i++)); do
    domain=$(( 10 + (base - 10 + 7 * i) % 90 ))
    log=$out/run_$i.log
    start=$(date +%s%N)
    ROS_DOMAIN_ID=$domain ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "$py" -m pytest -q "$@" \
        >"$log" 2>&1
    code=$?
    tenths=$(( ($(date +%s%N) - start) / 100000000 ))
    summary=$(grep -E '^(=+ )?[0-9]+ (passed|failed)|(passed|failed|error).* in [0-9.]+s' "$log" \
              | tail -1 | sed 's/=//g; s/^ *//; s/ *$//')
    if ((code == 0)); then
        passed=$((passed + 1)); verdict=passed
    else
        failed=$((failed + 1)); verdict=FAILED
        grep -E '^(FAILED|ERROR) ' "$log" | sed 's/^/    /'
    fi
    printf 'test_stress: %3d/%d %-6s %5d.%d s  domain %2d  %s\n' "$i" "$n" "$verdict" \
        $((tenths / 10)) $((tenths % 10)) \
        "$domain" "$summary"
done
echo "test_stress: $passed of $n repetition(s) passed, $failed failed (busy loops: $busy)"
((failed == 0))
