#!/usr/bin/env bash
# Final-weight hashes of short step-locked runs (TD3, TD7, SQT-TD3, SQT-TD7 on pendulum, single-
# and multi-process; SQT-TD7 with small networks on MuJoCo's hopper): a refactor that claims to change no behaviour must leave them all alone.
# Usage: scripts/sync-hashes.sh BIN_DIR OUT_DIR  (prints "run hash" lines)
set -euo pipefail
bin="$1/sqt"; out="$2"
mkdir -p "$out"
run() { # name, then sqt train flags
  local name="$1"; shift
  rm -rf "${out:?}/$name"
  "$bin" train --run "$out/$name" --sync --steps 3000 --start-steps 1000 --eval-every 1500 \
    --eval-episodes 2 --torch-threads 1 "$@" > "$out/$name.log" 2>&1
  echo "$name $(sed -n 's/.*"policy_weights_fnv1a": "\([0-9a-f]*\)".*/\1/p' "$out/$name/summary.json")"
}
run td3-s0 --algo td3 --seed 0 --single-process
run td3-s1 --algo td3 --seed 1 --single-process
run td7-s0 --algo td7 --seed 0 --single-process
run td7-s1 --algo td7 --seed 1 --single-process
run sqt-td3-s0 --algo sqt-td3 --seed 0 --single-process
run sqt-td7-s0 --algo sqt-td7 --seed 0 --single-process
run mp-td3-s0 --algo td3 --seed 0
run mp-td7-s0 --algo td7 --seed 0
run mj-sqt-td7-s0 --algo sqt-td7 --seed 0 --single-process --env hopper --physics mujoco \
  --hidden-dim 64 --zs-dim 64
