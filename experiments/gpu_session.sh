#!/usr/bin/env bash
# The `gpu` recipe on one GPU, end to end and resumable: demos -> SVA and DP-Tr training -> held-out evaluation.
#
#   bash experiments/gpu_session.sh            # every step not done yet; rerun after an interruption
#   MODELS="sva dp_tr uva dp" bash experiments/gpu_session.sh
#
# Steps (each skipped when its output exists, so a chain of time-limited invocations converges):
#   1. data:  python -m sva_jax.data.generate --suite tiny --demos 50 (128x128) into $DATA
#   2. train: python -m sva_jax.train --preset gpu --model M for every M in $MODELS, concurrently on the one GPU
#             (each process takes its share of the GPU's memory, below); every invocation stops itself after
#             $TIME_LIMIT_S seconds with a checkpoint and the next one resumes it exactly (--resume)
#   3. eval:  python -m sva_jax.eval --traces held_out (and --traces train: the policy's own training demos)
#             for every trained model, concurrently
# Logs go to $ROOT/logs; every eval's metrics.json is copied to $ROOT/results/$M-$TRACES.json.
# JAX's persistent compilation cache (sva_jax/runtime.py) makes reruns skip compilation.
# VIDEOS=N saves N rollout videos per task and evaluation (0 by default). RENDER_DEVICE (auto by default,
# below) chooses where every frame is rendered (sva_jax.sim.render.RenderDevice): cpu skips the GPU compile.
# PRESET / DEMOS / VALID / IMAGE_SIZE / MAX_EPISODE_STEPS / AFTER_SUCCESS select another preset's data (the CPU test uses tiny).
# Training gets --data.image-size $IMAGE_SIZE (frames are not resized behind the model's back); another size
# needs the model's sizes in TRAIN_FLAGS too (64: --vae.image-size 64 --vae.ch-mult 1 1 2 4 --dp.crop-size 58).
set -uo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/recipe_data.sh"  # PRESET DEMOS VALID IMAGE_SIZE MAX_EPISODE_STEPS AFTER_SUCCESS DATA
ROOT=${ROOT:-runs/$PRESET-session}
MODELS=${MODELS:-"sva dp_tr"}
TIME_LIMIT_S=${TIME_LIMIT_S:-0}
# each training process's share of the GPU's memory (MEM_FRACTION: the same for every model): 0.9 split between
# the models that train at once, the latent models (sva, uva) two parts each and the diffusion policies (dp,
# dp_tr) one: "sva dp_tr" 0.60 and 0.30. SVA's VAE step asks for one 18.42 GiB scratch buffer (H100), which it
# did not find in one piece of a 0.45 share (BUILD_NOTES.md, "The ninth run", "The tenth run")
MEM_FRACTION=${MEM_FRACTION:-}
mem_parts() { case $1 in sva|uva) echo 2 ;; *) echo 1 ;; esac; }
mem_total=0
for m in $MODELS; do mem_total=$((mem_total + $(mem_parts "$m"))); done
mem_fraction() {  # $1: a model of $MODELS
  if [[ -n "$MEM_FRACTION" ]]; then echo "$MEM_FRACTION"; return; fi
  awk -v p="$(mem_parts "$1")" -v t="$mem_total" 'BEGIN { printf "%.2f", 0.9 * p / (t > 0 ? t : 1) }'
}
TRAIN_FLAGS=${TRAIN_FLAGS:-}
EVAL_FLAGS=${EVAL_FLAGS:-}  # extra sva_jax.eval flags (e.g. --seeds 1), for every evaluation
EVAL_SETS=${EVAL_SETS:-"held_out train"}
VIDEOS=${VIDEOS:-0}  # rollouts per task each evaluation saves as mp4 (the first of each task, pass or fail)
RENDER_DEVICE=${RENDER_DEVICE:-auto}  # cpu: frames rendered on the host, no GPU compile of the renderer;
# auto: cpu where the host renders >= $CPU_RENDER_FPS frames/s (measured first: 32 s of the tenth run, when MJX's
# reset was compiled for the probe's poses; MuJoCo's C kinematics pose them since), i.e. a session's
# ~25,000 frames in under 3 minutes, less than the renderer's GPU compile (4.3 min H100, 6.7 min H200);
# an H200 host's 16 cores rendered 299 frames/s, and the full recipe ran in 17 min 40 s (BUILD_NOTES.md).
# default: the default backend (the GPU), its render compile paid once per machine
CPU_RENDER_FPS=${CPU_RENDER_FPS:-150}
mkdir -p "$ROOT/logs" "$ROOT/results"
export PYTHONUNBUFFERED=1
echo "$(stamp) start: PRESET=$PRESET DEMOS=$DEMOS IMAGE_SIZE=$IMAGE_SIZE AFTER_SUCCESS=$AFTER_SUCCESS MODELS=\"$MODELS\" RENDER_DEVICE=$RENDER_DEVICE" \
  "TRAIN_FLAGS=\"$TRAIN_FLAGS\" EVAL_FLAGS=\"$EVAL_FLAGS\""  # the end-to-end time runs from this line

# Every declared dependency first: a machine without one stops here, not after its data generation.
deps=$(python -m experiments.check_deps --optional imageio-ffmpeg) || { echo "$(stamp) dependencies: FAILED"; echo "$deps"; exit 1; }
if [[ "$deps" == *"missing: imageio-ffmpeg"* && "$VIDEOS" != 0 ]]; then
  echo "$(stamp) dependencies: no imageio-ffmpeg, so no videos (VIDEOS=0)"; VIDEOS=0
fi
recipe_data_dir || exit 1

bench_models() {  # train-step benchmark with and without the latent cache, while the demos are generated
  for c in latent-cache no-latent-cache; do
    [[ -f "$ROOT/results/bench_models_$c.json" ]] && continue
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 python -m sva_jax.bench models --preset "$PRESET" --model sva "--$c" \
      --out "$ROOT/results/bench_models_$c.json" >>"$ROOT/logs/bench.log" 2>&1
  done
}
bench_pid=
if [[ "${BENCH:-0}" == 1 ]]; then bench_models & bench_pid=$!; fi

if [[ "$RENDER_DEVICE" == auto ]]; then
  [[ -f "$ROOT/results/render_host_cpu.json" ]] || python -m experiments.render_compile --render-device cpu --batch 64 \
    --image-size "$IMAGE_SIZE" --out "$ROOT/results/render_host_cpu.json" >"$ROOT/logs/render_host_cpu.log" 2>&1
  fps=$(python -c "import json, sys; print(int(json.load(open(sys.argv[1]))[-1]['frames_per_s']))" \
    "$ROOT/results/render_host_cpu.json" 2>/dev/null || echo 0)
  RENDER_DEVICE=default; (( fps >= CPU_RENDER_FPS )) && RENDER_DEVICE=cpu
  echo "$(stamp) render device: $RENDER_DEVICE (the host CPU renders $fps frames/s; cpu from $CPU_RENDER_FPS)"
fi

recipe_data || exit 1
cp "$DATA/generate_report.json" "$ROOT/results/generate_report.json"  # comes back with the results

train_one() {
  local model=$1 run="$ROOT/$1" resume=()
  [[ -f "$run/config.json" ]] && resume=(--resume)
  [[ -f "$run/finetune/done.json" ]] && return 0
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(mem_fraction "$model") python -m sva_jax.train --preset "$PRESET" --model "$model" \
    --run-dir "$run" --data.data-dir "$DATA" --data.image-size "$IMAGE_SIZE" --data.after-success "$AFTER_SUCCESS" \
    --time-limit-s "$TIME_LIMIT_S" "${resume[@]}" $TRAIN_FLAGS \
    >>"$ROOT/logs/train-$model.log" 2>&1
}

eval_one() {
  local model=$1 traces=$2 run="$ROOT/$1"
  [[ -f "$ROOT/results/$model-$traces.json" ]] && return 0
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(mem_fraction "$model") python -m sva_jax.eval --run-dir "$run" --traces "$traces" \
    --videos-per-task "$VIDEOS" --render-device "$RENDER_DEVICE" --no-progress $EVAL_FLAGS >>"$ROOT/logs/eval-$model-$traces.log" 2>&1 \
    && cp "$run/eval/$traces/metrics.json" "$ROOT/results/$model-$traces.json"
}

run_model() {  # train, then evaluate on every trace set: each model's results arrive as soon as it is done
  local m=$1
  train_one "$m" || { echo "$(stamp) train $m: stopped early or failed (rerun to resume)"; return 1; }
  echo "$(stamp) train $m: done"
  for traces in $EVAL_SETS; do
    eval_one "$m" "$traces" && echo "$(stamp) eval $m --traces $traces: done" \
      || { echo "$(stamp) eval $m --traces $traces: FAILED"; return 1; }
  done
}

[[ -n "$bench_pid" ]] && { wait "$bench_pid"; echo "$(stamp) bench: done"; }
echo "$(stamp) models: $MODELS (concurrently; memory:$(for m in $MODELS; do printf ' %s %s' "$m" "$(mem_fraction "$m")"; done))"
pids=()
for m in $MODELS; do run_model "$m" & pids+=($!); done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
echo "$(stamp) done (status $status); results in $ROOT/results"
exit $status
