#!/usr/bin/env bash
# Run the whole test suite ROUNDS times in a row from a clean clone, under a CPU load that
# keeps every core busy, and print pass/fail per round and the total. No retry: every round
# counts; the exit status is 0 only when every round passed.
#
# Steps: clone the committed HEAD of this repository into a scratch directory (uncommitted
# changes are not in it: that is the point of a clean clone), set up the clone's .venv with
# its own `make venv` (pip reuses its download cache, so no package is fetched twice), start
# scripts/cpu_load.py (LOAD_WORKERS Python busy loops, by default one per core), run
# `pytest -q test` in the clone ROUNDS times one after the other, and stop the load. The
# load stops on every exit path (trap on EXIT, INT and TERM; cpu_load.py also watches this
# shell's pid and stops after 4 h in any case).
#
# Usage: scripts/stress_suite.sh [--dry-run] [ROUNDS [PYTEST_ARGS...]]
#   --dry-run     print what would run (clone, venv, load, pytest commands), run nothing
#   ROUNDS        rounds of the whole suite (default 3)
#   PYTEST_ARGS   passed to every round's pytest after `-q test` (e.g. -k test_ros_harness
#                 to try the script on a tiny subset)
# Environment: LOAD_WORKERS (busy processes, default `nproc`), PYTHON (interpreter of the
# clone's venv, default python3.11, as in the Makefile), STRESS_DIR (scratch directory,
# default a new one under ${TMPDIR:-/tmp}). Each round's pytest output is kept in
# $STRESS_DIR/round-N.txt; the clone is removed when every round passed.
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
dry_run=0
if [ "${1:-}" = "--dry-run" ]; then
    dry_run=1
    shift
fi
rounds=${1:-3}
shift $(( $# < 1 ? $# : 1 ))
pytest_args=("$@")
case "$rounds" in
    ''|*[!0-9]*|0) echo "stress_suite.sh: ROUNDS: expected an integer >= 1, got '$rounds'" >&2
                   exit 2 ;;
esac
workers=${LOAD_WORKERS:-$(nproc)}
python=${PYTHON:-python3.11}
dir=${STRESS_DIR:-}
if [ "$dry_run" -eq 1 ]; then
    dir=${dir:-${TMPDIR:-/tmp}/skidsync-suite.XXXXXX}
else
    dir=${dir:-$(mktemp -d "${TMPDIR:-/tmp}/skidsync-suite.XXXXXX")}
    mkdir -p "$dir"
fi
clone="$dir/clone"
clone_command=(git clone --quiet --no-hardlinks "$repo" "$clone")
venv_command=(make -C "$clone" venv "PYTHON=$python")
load_command=("$clone/.venv/bin/python" "$clone/scripts/cpu_load.py" --workers "$workers"
              --seconds 14400 --watch-pid $$)
round_command=(.venv/bin/python -m pytest -q -p no:cacheprovider test "${pytest_args[@]}")
echo "stress-suite: $rounds rounds of the whole suite ($(printf '%q ' "${round_command[@]}"))" \
     "in a clean clone" \
     "of $(git -C "$repo" rev-parse --short HEAD) under $workers busy processes; logs in $dir"
if [ "$dry_run" -eq 1 ]; then
    echo "dry run: ${clone_command[*]}"
    echo "dry run: ${venv_command[*]}"
    echo "dry run: ${load_command[*]} &"
    for round in $(seq 1 "$rounds"); do
        echo "dry run: round $round/$rounds: (cd $clone && $(printf '%q ' "${round_command[@]}"))" \
             "> $dir/round-$round.txt"
    done
    echo "dry run: stop the load"
    exit 0
fi
if ! "${clone_command[@]}"; then
    echo "stress-suite: git clone of $repo failed" >&2
    exit 1
fi
if ! "${venv_command[@]}" >"$dir/venv.txt" 2>&1; then
    echo "stress-suite: make venv failed in the clone (see $dir/venv.txt)" >&2
    exit 1
fi
load=
stop_load() {
    if [ -n "$load" ]; then
        kill "$load" 2>/dev/null
        wait "$load" 2>/dev/null
        load=
    fi
}
trap stop_load EXIT
trap 'stop_load; exit 130' INT
trap 'stop_load; exit 143' TERM
"${load_command[@]}" &
load=$!
passed=0
for round in $(seq 1 "$rounds"); do
    start=$(date +%s)
    out="$dir/round-$round.txt"
    (cd "$clone" && "${round_command[@]}") >"$out" 2>&1
    status=$?
    summary=$(tail -n 1 "$out")
    if [ "$status" -eq 0 ]; then
        passed=$((passed + 1))
        result="passed ($summary)"
    else
        result="FAILED, status $status ($summary; see $out)"
    fi
    echo "round $round/$rounds: $result in $(( $(date +%s) - start )) s"
done
stop_load
echo "stress-suite: $passed/$rounds rounds passed ($workers busy processes)"
if [ "$passed" -eq "$rounds" ]; then
    rm -rf "$clone"
fi
[ "$passed" -eq "$rounds" ]
