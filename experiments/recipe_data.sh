# The recipe's demos, sourced by gpu_session.sh and vae_traces_session.sh: their sizes from the environment,
# recipe_data_dir (the trainer's own folder name for them, DataConfig.resolved_dir, unless DATA is set) and
# recipe_data (python -m sva_jax.data.generate into $DATA on $RENDER_DEVICE, unless its report is there).
PRESET=${PRESET:-gpu}
DEMOS=${DEMOS:-50}
VALID=${VALID:-5}
IMAGE_SIZE=${IMAGE_SIZE:-128}
MAX_EPISODE_STEPS=${MAX_EPISODE_STEPS:-}
AFTER_SUCCESS=${AFTER_SUCCESS:-0}  # steps the demos go on after their first success (generate --after-success)
DATA=${DATA:-}
stamp() { date +%H:%M:%S; }

recipe_data_dir() {
  [[ -n "$DATA" ]] && return 0
  DATA=$(python -c "import sys; from sva_jax.config import DataConfig
print(DataConfig(image_size=int(sys.argv[1]), demos=int(sys.argv[2]), after_success=int(sys.argv[3])).resolved_dir())" \
    "$IMAGE_SIZE" "$DEMOS" "$AFTER_SUCCESS") || { echo "$(stamp) data folder: FAILED"; return 1; }
}

recipe_data() {
  [[ -f "$DATA/generate_report.json" ]] && return 0
  echo "$(stamp) data: generating into $DATA"
  XLA_PYTHON_CLIENT_MEM_FRACTION=${GEN_MEM_FRACTION:-0.6} python -m sva_jax.data.generate --suite tiny --demos "$DEMOS" \
    --valid "$VALID" --image-size "$IMAGE_SIZE" --out "$DATA" --render-device "$RENDER_DEVICE" \
    ${MAX_EPISODE_STEPS:+--max-steps "$MAX_EPISODE_STEPS"} --after-success "$AFTER_SUCCESS" \
    >"$ROOT/logs/generate.log" 2>&1 || { echo "$(stamp) data: FAILED (see $ROOT/logs/generate.log)"; return 1; }
  echo "$(stamp) data: done"
}
