#!/usr/bin/env bash
# Short GPU measurements that need no dataset, concurrently (compilation is CPU-bound):
#   the SVA train step with and without the latent cache (python -m sva_jax.bench models), and the
#   renderer's compile time from an empty cache, with and without shadow rays (experiments/render_compile.py).
# Writes experiments/results/*.json (or $RESULTS).
set -uo pipefail
RESULTS=${RESULTS:-experiments/results}
mkdir -p "$RESULTS"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.2
dev=$(python -c "import jax; print(jax.devices()[0].device_kind.split()[1].lower())" 2>/dev/null || echo gpu)
for c in latent-cache no-latent-cache; do
  SVA_JAX_CACHE=0 python -m sva_jax.bench models --preset gpu --model sva "--$c" \
    --out "$RESULTS/bench_models_${dev}_$c.json" > "$RESULTS/bench_models_${dev}_$c.log" 2>&1 &
done
for v in shadows no_shadows; do
  python -m experiments.render_compile --variant "$v" --out "$RESULTS/render_compile_${dev}_$v.json" \
    > "$RESULTS/render_compile_${dev}_$v.log" 2>&1 &
done
wait
grep -h -v "warp\|cpu_aot\|pjrt" "$RESULTS"/*_"${dev}"_*.log | tail -20
