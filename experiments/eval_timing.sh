#!/usr/bin/env bash
# Wall time of the full held-out evaluation of the tiny suite (5 traces x 3 seeds per task = 90 episodes)
# with a gpu-preset SVA on one GPU. A timing run: the model is trained for a few hundred steps only, so it
# rarely succeeds and most episodes run to their step limit (the slowest case for the evaluator).
#
#   bash experiments/eval_timing.sh train   # data generation (if missing) + training; resumes if cut short
#   bash experiments/eval_timing.sh eval    # python -m sva_jax.eval --traces held_out on that run
#
# Set JAX_COMPILATION_CACHE_DIR to reuse compiled programs across invocations on one machine.
set -euo pipefail
RUN=${RUN:-runs/gpu-sva-timing}
case "${1:-}" in
  train)
    resume=()
    [[ -f "$RUN/config.json" ]] && resume=(--resume)
    python -m sva_jax.train --preset gpu --run-dir "$RUN" "${resume[@]}" \
      --vae-stage.steps 100 --pretrain.steps 20 --finetune.steps 100 --time-limit-s "${TIME_LIMIT_S:-0}"
    ;;
  eval)
    python -m sva_jax.eval --traces held_out --run-dir "$RUN" --no-progress
    ;;
  *)
    echo "usage: $0 train|eval" >&2
    exit 2
    ;;
esac
