#!/usr/bin/env bash
# The venv install of `make demo` / `make test`, uv against pip, side by side in one run.
#
# Each round clones HEAD into a new temporary folder and runs scripts/install.sh there with an
# empty HOME (no pip or uv cache), once with JUMPSTART_INSTALLER=uv and once with =pip, the order
# alternating between rounds; prints each wall time and the pip / uv ratio per round.
#
#   bash benchmarks/install_speed.sh [ROUNDS]     ROUNDS: 1 by default
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-1}"
head="$(git rev-parse HEAD)"
echo "install_speed at ${head:0:7}, $(date -u +%FT%TZ), load $(cut -d' ' -f1-3 /proc/loadavg)"
one() {  # one METHOD: seconds of a fresh install with METHOD
  local tmp t0
  tmp="$(mktemp -d)"
  git clone --quiet "$PWD" "$tmp/repo"
  mkdir "$tmp/home"
  t0=$EPOCHREALTIME
  (cd "$tmp/repo" && HOME="$tmp/home" JUMPSTART_INSTALLER="$1" bash scripts/install.sh >/dev/null)
  awk -v a="$t0" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }'
  rm -rf "$tmp"
}
for ((r = 1; r <= rounds; r++)); do
  if ((r % 2)); then uv=$(one uv); pip=$(one pip); else pip=$(one pip); uv=$(one uv); fi
  awk -v r="$r" -v u="$uv" -v p="$pip" \
    'BEGIN { printf "round %d: uv %.1f s, pip %.1f s, pip / uv %.2f\n", r, u, p, p / u }'
done
echo "end $(date -u +%FT%TZ), load $(cut -d' ' -f1-3 /proc/loadavg)"
