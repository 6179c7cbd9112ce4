#!/usr/bin/env bash
# Copies the finished runs of a study into a committable folder and regenerates its tables
# and plots there: each finished run's config.toml and summary.json in the study's own layout
# (never checkpoints, replays or recordings), `table.md`, `q_bias.md`, `runs.csv`,
# `curves.png`, `q_bias.png` and `lengths.png` (mean evaluation episode length). Everything in DEST comes from DEST alone, so
# `sqt table DEST` and `sqt plot DEST` give the same files from the repository.
#
#   scripts/collect-study.sh studies/sqt-vs-td7 experiments/sqt-vs-td7 [sqt binary] [table flags...]
set -euo pipefail
src=${1:?study directory}
dest=${2:?destination}
sqt=${3:-target/release/sqt}
shift $(( $# < 3 ? $# : 3 ))

mkdir -p "$dest"
copied=0
while IFS= read -r summary; do
  run=$(dirname "$summary")
  # A run stopped by a signal is not finished.
  if grep -q '"stopped_by_signal": true' "$summary"; then continue; fi
  rel=${run#"$src"/}
  mkdir -p "$dest/$rel"
  cp "$run/config.toml" "$run/summary.json" "$dest/$rel/"
  copied=$((copied + 1))
done < <(find "$src" -name summary.json -not -path '*/logs/*' | sort)
[ -f "$src/study.toml" ] && cp "$src/study.toml" "$dest/study.toml"
echo "copied $copied finished runs into $dest"

"$sqt" table "$dest" "$@" -o "$dest/table.md"
"$sqt" table "$dest" --metric q_bias "$@" -o "$dest/q_bias.md"
"$sqt" table "$dest" --csv -o "$dest/runs.csv"
"$sqt" plot "$dest" -o "$dest/curves.png"
"$sqt" plot "$dest" --metric q_bias -o "$dest/q_bias.png"
"$sqt" plot "$dest" --metric length -o "$dest/lengths.png"
