#!/usr/bin/env bash
# Does the `gpu` preset's VAE learn the trace line at 128x128? The recipe's demos, then three vae stages one
# after another, then `python -m experiments.vae_traces` on all three (line IoU, where the trace ends):
#   frames800: frames only, $STEPS steps (the 41 / 90 run's VAE)   trace800: trace fraction $FRACTION, $STEPS steps
#   trace1600: trace fraction $FRACTION, twice the steps
# Resumable like gpu_session.sh (a step whose output exists is skipped); about 9 min on an H100 (data 2 min 48 s,
# then 3,200 VAE steps at about 8.5 a second and their compiles; estimated from the recipe's VAE stage).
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
  python -m sva_jax.train --preset "$PRESET" --model sva --stage vae \
    --run-dir "$run" --data.data-dir "$DATA" --data.image-size "$IMAGE_SIZE" --data.after-success "$AFTER_SUCCESS" \
    "${resume[@]}" $TRAIN_FLAGS "$@" >>"$ROOT/logs/train-$name.log" 2>&1
}
# One after another: three side by side on one H100 had not logged a step 7 minutes after the data (each
# still compiling, its autotuner timing kernels on a GPU the other two kept busy); the two later ones may load
# the first's compiled program from JAX's persistent cache where their shapes match (not measured).
runs=(frames800 trace800 trace1600)
status=0
vae_run frames800 --vae-stage.steps "$STEPS" && echo "$(stamp) vae frames800: done" || status=1
vae_run trace800 --vae-stage.steps "$STEPS" --vae.trace-fraction "$FRACTION" && echo "$(stamp) vae trace800: done" || status=1
vae_run trace1600 --vae-stage.steps $((2 * STEPS)) --vae.trace-fraction "$FRACTION" && echo "$(stamp) vae trace1600: done" || status=1
echo "$(stamp) vae stages: status $status"
if (( status == 0 )) && [[ ! -f "$ROOT/results/vae_traces.json" ]]; then
  python -m experiments.vae_traces "${runs[@]/#/$ROOT/}" --windows "$WINDOWS" --out "$ROOT/results/vae_traces.json" \
    --png-dir "$ROOT/results" >"$ROOT/logs/vae_traces.log" 2>&1 || status=1
fi
echo "$(stamp) done (status $status); results in $ROOT/results"
exit $status
