#!/usr/bin/env bash
# Does the `gpu` preset's VAE learn the trace line at 128x128? The recipe's demos, then three vae stages side by
# side on the one GPU, then `python -m experiments.vae_traces` on all three (line IoU, where the trace ends):
#   frames800: frames only, $STEPS steps (the 41 / 90 run's VAE)   trace800: trace fraction $FRACTION, $STEPS steps
#   trace1600: trace fraction $FRACTION, twice the steps
# Resumable like gpu_session.sh (a step whose output exists is skipped); about 6 min after start on an H100.
#
#   ROOT=runs/vae-traces-session bash experiments/vae_traces_session.sh
#   (poll_session.sh with the same ROOT follows it and archives $ROOT/results)
# PRESET / DEMOS / VALID / IMAGE_SIZE / MAX_EPISODE_STEPS / AFTER_SUCCESS / DATA (experiments/recipe_data.sh, as for
# gpu_session.sh) / STEPS / WINDOWS / TRAIN_FLAGS: other sizes (the CPU test uses tiny).
set -uo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/recipe_data.sh"  # PRESET DEMOS VALID IMAGE_SIZE MAX_EPISODE_STEPS AFTER_SUCCESS DATA
STEPS=${STEPS:-800}  # the gpu preset's vae stage
FRACTION=${FRACTION:-0.25}
WINDOWS=${WINDOWS:-64}  # held-out windows scored
TRAIN_FLAGS=${TRAIN_FLAGS:-}
ROOT=${ROOT:-runs/vae-traces-session}
RENDER_DEVICE=${RENDER_DEVICE:-cpu}  # an H100 / H200 host's 16 cores render ~300 frames/s (gpu_session.sh)
mkdir -p "$ROOT/logs" "$ROOT/results"
export PYTHONUNBUFFERED=1
echo "$(stamp) start: PRESET=$PRESET DEMOS=$DEMOS IMAGE_SIZE=$IMAGE_SIZE STEPS=$STEPS FRACTION=$FRACTION"
recipe_data_dir && recipe_data || exit 1

vae_run() {  # NAME, then sva_jax.train flags of its own
  local name=$1 run="$ROOT/$1" resume=(); shift
  [[ -f "$run/vae/done.json" ]] && return 0
  [[ -f "$run/config.json" ]] && resume=(--resume)
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 python -m sva_jax.train --preset "$PRESET" --model sva --stage vae \
    --run-dir "$run" --data.data-dir "$DATA" --data.image-size "$IMAGE_SIZE" --data.after-success "$AFTER_SUCCESS" \
    "${resume[@]}" $TRAIN_FLAGS "$@" >>"$ROOT/logs/train-$name.log" 2>&1
}
runs=(frames800 trace800 trace1600)
pids=()
vae_run frames800 --vae-stage.steps "$STEPS" & pids+=($!)
vae_run trace800 --vae-stage.steps "$STEPS" --vae.trace-fraction "$FRACTION" & pids+=($!)
vae_run trace1600 --vae-stage.steps $((2 * STEPS)) --vae.trace-fraction "$FRACTION" & pids+=($!)
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
echo "$(stamp) vae stages: status $status"
if (( status == 0 )) && [[ ! -f "$ROOT/results/vae_traces.json" ]]; then
  python -m experiments.vae_traces "${runs[@]/#/$ROOT/}" --windows "$WINDOWS" --out "$ROOT/results/vae_traces.json" \
    --png-dir "$ROOT/results" >"$ROOT/logs/vae_traces.log" 2>&1 || status=1
fi
echo "$(stamp) done (status $status); results in $ROOT/results"
exit $status
