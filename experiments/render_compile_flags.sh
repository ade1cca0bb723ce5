#!/usr/bin/env bash
# The renderer's GPU compile from an empty cache under XLA flags that trade kernel optimization or fusion for
# compile time, all at once (compilation is host-bound: concurrent processes inflate each other's times a
# little, so the baseline runs beside them and is the comparison). Each variant appends its row to
# $RESULTS/${NAME}_I.json when it finishes (experiments/render_compile.py; the same checksum means the same
# frames). A flag this XLA does not know stops only its own process (its log says so).
#   setsid nohup bash experiments/render_compile_flags.sh > /tmp/rcf.log 2>&1 < /dev/null &
set -uo pipefail
RESULTS=${RESULTS:-experiments/results}
NAME=${NAME:-render_compile_flags}
mkdir -p "$RESULTS"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.1
variants=(
  ""                                                # what ships
  "--xla_gpu_enable_reduction_epilogue_fusion=false"  # no elementwise work fused after the nearest-hit reduce
  "--xla_llvm_disable_expensive_passes=true"        # LLVM without its costliest passes
  "--xla_gpu_disable_gpuasm_optimizations=true"     # ptxas at -O0
  "--xla_backend_optimization_level=0"              # XLA's backend (LLVM) at -O0
)
i=0
for f in "${variants[@]}"; do
  XLA_FLAGS="$f" python -m experiments.render_compile --out "$RESULTS/${NAME}_$i.json" ${BATCH:+--batch "$BATCH"} \
    > "$RESULTS/${NAME}_$i.log" 2>&1 &
  i=$((i + 1))
done
# What the slow fusion is: the optimized HLO of the render program (jit(render_frames)), as text, from a
# sixth process that compiles it with the default flags and dumps it (not timed against the others).
XLA_FLAGS="--xla_dump_to=$RESULTS/${NAME}_dump --xla_dump_hlo_as_text --xla_dump_hlo_module_re=.*render_frames.*" \
  python -m experiments.render_compile --out "$RESULTS/${NAME}_dump.json" ${BATCH:+--batch "$BATCH"} > "$RESULTS/${NAME}_dump.log" 2>&1 &
wait
# The same program on the host's CPU (--render-device cpu), alone on the machine: its compile and frames/s
# are what a session that renders there pays instead of the GPU compile.
python -m experiments.render_compile --render-device cpu --out "$RESULTS/${NAME}_host_cpu.json" ${BATCH:+--batch "$BATCH"} \
  > "$RESULTS/${NAME}_host_cpu.log" 2>&1
tar czf "$RESULTS/${NAME}_hlo.tgz" -C "$RESULTS/${NAME}_dump" $(cd "$RESULTS/${NAME}_dump" 2>/dev/null \
  && ls | grep -E "after_optimizations(\.txt|-buffer-assignment)" | head -4) 2>/dev/null && rm -rf "$RESULTS/${NAME}_dump"
grep -h "compile_s" "$RESULTS/${NAME}"_*.log
