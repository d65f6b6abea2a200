#!/usr/bin/env bash
# `make demo`'s steps after the set-up, each timed; the time of every phase is printed at the end.
#
#   bash scripts/demo.sh [START]    START: when `make demo` began (seconds since the epoch, as
#                                   `date +%s.%N` prints), so the set-up (venv, Debian packages)
#                                   is a phase of its own; without it the set-up is not shown.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
home="${JUMPSTART_ZOO_HOME:-$HOME/.cache/jumpstart_zoo}"
id=bc/demo-invertedpendulum-expert/p95
log="$home/audit/demo-bc-p95.mcap"
names=()
seconds=()
t_begin=$EPOCHREALTIME
if [ -n "${1:-}" ]; then
  names+=("set-up (virtual environment, Debian packages)")
  seconds+=("$(awk -v a="$1" -v b="$t_begin" 'BEGIN { printf "%.1f", b - a }')")
fi

phase() {  # phase NAME COMMAND...: run COMMAND, remember how long it took
  local name="$1" t0=$EPOCHREALTIME
  shift
  "$@"
  names+=("$name")
  seconds+=("$(awk -v a="$t0" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }')")
}

phase "demo: datasets, 28 sweep trials, 5 p95 seeds, leaderboard, bars" "$BIN/jumpstart-zoo" demo
phase "leaderboard plot" "$BIN/jumpstart-zoo" analyze leaderboard --zoo "$home/zoo" --by action_space \
  --plot "$home/leaderboard.png"
phase "baseline $id" "$BIN/jumpstart-zoo" baseline "$id"
phase "evaluate $id: 20 episodes, MCAP log, 1 video" "$BIN/jumpstart-eval" run "$id" --episodes 20 \
  --mcap "$log" --record --video "$home/zoo/videos/$id" --video-episodes 1
phase "audit --replay of that log" "$BIN/jumpstart-eval" audit "$log" --replay
# The study's protocol (seeded resets, 10 envs, PointMaze's 10,000-step limit, its references)
# with 10 episodes instead of its 100: each runs 10,000 steps (PointMaze continues past the goal),
# and the 100 random-policy episodes of the references (1M steps) are computed once, cached.
phase "re-evaluate bc/demo-pointmaze-umaze/best: jumpstart-study, 10 episodes" "$BIN/jumpstart-eval" run \
  bc/demo-pointmaze-umaze/best --protocol jumpstart-study --episodes 10 --record

echo
echo "make demo, time of each phase:"
total=0
for i in "${!names[@]}"; do
  printf '  %8.1f s  %s\n' "${seconds[$i]}" "${names[$i]}"
done
start="${1:-$t_begin}"
printf '  %8.1f s  in all\n' "$(awk -v a="$start" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }')"
